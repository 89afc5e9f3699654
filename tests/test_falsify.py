"""Falsification: the three methods, BO details, stores (determinism, kill -9 resume), ground truth."""

import dataclasses
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.cli import main
from marlrefine.config import load_config
from marlrefine.envs.base import ParamSpace
from marlrefine.experiment import load_policy
from marlrefine.falsification import falsify_policy
from marlrefine.falsify import BOFalsifier, BOFitWarning, make_falsifier
from marlrefine.falsify.campaign import exhaustive_counterexamples
from marlrefine.falsify.store import StoreError, read_records

POLICY = "policies/gridworld"


@pytest.fixture(scope="module")
def shipped():
    policy, _, cfg, _ = load_policy(POLICY)
    return policy, load_config("configs/gridworld.toml")


def with_falsify(cfg, **kw):
    return dataclasses.replace(cfg, falsify=dataclasses.replace(cfg.falsify, **kw))


def toy(p):
    return np.stack([np.sin(6 * p[:, 0]) + 0.5 - p[:, 1], p[:, 1] + 0.2], 1)


@pytest.mark.parametrize("method", ["bo", "random", "sobol"])
def test_proposals_are_valid_unique_and_seeded(method):
    space = ParamSpace(["a", "k"], [0, 0], [1, 5], integer=[False, True], constraint=lambda p: p[:, 1] != 3)
    runs = []
    for _ in range(2):
        f = make_falsifier(method, space, seed=3, initial=4, candidates=256)
        for _ in range(5):
            x = f.ask(4)
            assert len(x) == 4 and space.valid(x).all()
            f.tell(x, toy(x))
        assert len({tuple(r) for r in f.X}) == len(f.X)  # never re-evaluated
        runs.append(f.X)
    assert np.array_equal(runs[0], runs[1])


def test_bo_excludes_a_ball_around_each_counterexample():
    space = ParamSpace(["a", "b"], [0, 0], [1, 1])
    f = BOFalsifier(space, seed=0, initial=4, candidates=512, exclusion_radius=0.2)
    for _ in range(6):
        x = f.ask(3)
        if f.violated.any():
            d = np.sqrt(((x[:, None] - f.counterexamples[None]) ** 2).sum(-1))
            assert (d > 0.2).all()
        f.tell(x, toy(x))
    assert f.violated.any()


@pytest.mark.parametrize("acquisition, fit", [("qlogei", "fit_model"), ("fast", "_fit_fast")])
def test_bo_fit_failure_warns_and_falls_back(monkeypatch, acquisition, fit):
    space = ParamSpace(["a", "b"], [0, 0], [1, 1])
    f = BOFalsifier(space, seed=0, initial=2, acquisition=acquisition)
    x = f.ask(2)
    f.tell(x, toy(x))

    from linear_operator.utils.errors import NotPSDError

    def not_psd():
        raise NotPSDError("matrix not positive definite")

    monkeypatch.setattr(f, fit, not_psd)
    with pytest.warns(BOFitWarning, match="space-filling"):
        y = f.ask(4)
    assert len(y) == 4 and f.fallbacks == 1

    def bug():  # anything but a documented numerical failure is not hidden
        raise AttributeError("a bug")

    monkeypatch.setattr(f, fit, bug)
    with pytest.raises(AttributeError, match="a bug"):
        f.ask(4)


def test_a_fallback_batch_is_marked_in_the_store_and_counted(monkeypatch, tmp_path):
    from marlrefine.falsify.campaign import Campaign, run_campaign
    from marlrefine.falsify.store import EvaluationStore, read_records, store_counts

    space = ParamSpace(["a", "b"], [0, 0], [1, 1])
    f = BOFalsifier(space, seed=0, initial=2, acquisition="qlogei")
    calls = {"n": 0}
    real = f.fit_model

    def second_fit_fails():
        calls["n"] += 1
        if calls["n"] == 2:
            raise torch.linalg.LinAlgError("cholesky failed")
        return real()

    monkeypatch.setattr(f, "fit_model", second_fit_fails)

    class Toy:
        param_space = space
        spec = type("S", (), {"name": "toy"})()

        def evaluate(self, params, seeds):
            from marlrefine.rl.evaluate import SpecOutcome
            y = toy(params)
            return SpecOutcome(y.min(1), y, y.min(1) < 0, np.where(y.min(1) < 0, 1, -1), [[] for _ in params])

    store = EvaluationStore(tmp_path / "toy.jsonl", {"toy": 1})
    with pytest.warns(BOFitWarning):
        run_campaign(Toy(), Campaign(Toy.spec, f, store, budget=8, batch=2, seed=0))
    marked = sorted({r["batch"] for r in read_records(tmp_path / "toy.jsonl") if r.get("fallback")})
    assert len(marked) == 1 and store_counts(tmp_path / "toy.jsonl").fallbacks == 1


def test_bo_finds_more_failures_than_random_on_a_smooth_toy_problem():
    """BO concentrates on the failing region of a smooth toy problem more than random does."""
    space = ParamSpace(["a", "b"], [0, 0], [1, 1])
    found = {}
    for m in ("bo", "random"):
        f = make_falsifier(m, space, seed=1, initial=6, candidates=512, exclusion_radius=0.0)
        for _ in range(8):
            x = f.ask(4)
            f.tell(x, toy(x))
        found[m] = int(f.violated.sum())
    assert found["bo"] > found["random"]


def test_gp_marginals_are_the_joint_posteriors_diagonal():
    """The fast acquisition's per-row posterior (no N x N covariance) gives BoTorch's posterior
    means bit for bit and its variances to rounding, on a fit with two conjuncts."""
    from marlrefine.falsify.bo import fit_conjunct_gps, gp_marginal

    rng = np.random.default_rng(3)
    x = rng.uniform(size=(60, 3))
    y = np.stack([np.sin(4 * x[:, 0]) + x[:, 1], np.cos(3 * x[:, 2])], 1) + 0.05 * rng.standard_normal((60, 2))
    rows = torch.as_tensor(rng.uniform(size=(300, 3)))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        models = fit_conjunct_gps(x, y)
    for gp in models:
        mean, var = gp_marginal(gp, rows)
        with torch.no_grad():
            joint = gp.posterior(rows)
        assert torch.equal(mean, joint.mean.squeeze(-1))
        torch.testing.assert_close(var, joint.variance.squeeze(-1), rtol=1e-7, atol=1e-12)
        assert mean.shape == var.shape == (300,) and bool((var > 0).all())


@pytest.mark.parametrize("acquisition", ["qlogei", "fast"])
def test_both_bo_acquisitions_beat_random_are_seeded_and_keep_their_batch_apart(acquisition):
    space = ParamSpace(["a", "b"], [0, 0], [1, 1])
    runs = []
    for _ in range(2):
        f = make_falsifier("bo", space, seed=1, initial=6, candidates=512, exclusion_radius=0.05,
                           acquisition=acquisition)
        for _ in range(8):
            x = f.ask(4)
            d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))[np.triu_indices(4, 1)]
            if acquisition == "fast":
                assert (d > 0.05).all()  # each pick removes the candidates within the radius
            f.tell(x, toy(x))
        runs.append(f.X)
    assert np.array_equal(runs[0], runs[1])
    rnd = make_falsifier("random", space, seed=1)
    for _ in range(8):
        x = rnd.ask(4)
        rnd.tell(x, toy(x))
    assert f.violated.sum() > rnd.violated.sum()
    if acquisition == "fast":
        assert f._hypers is not None  # the next fit starts from these


def test_the_configured_acquisition_is_the_one_bo_runs_and_qlogei_stays_out_of_store_identities(tmp_path, shipped):
    from marlrefine.falsification import open_campaign

    _, cfg = shipped
    env = env_from(cfg, 1)
    identity = {"method": "bo", "seed": 0, "batch": 4, "deterministic": True, "policy": "p", "env": {"id": "grid"}}
    for acquisition in ("qlogei", "fast"):
        options = with_falsify(cfg, acquisition=acquisition).falsify.bo_options()
        campaign = open_campaign(specs_from(cfg)[0], env.param_space, tmp_path / acquisition, identity, 8, options)
        assert campaign.falsifier.acquisition == acquisition  # "qlogei" once ran "fast", the falsifier's default
        header = json.loads((tmp_path / acquisition / "falsify" / f"{campaign.spec.name}.jsonl").read_text()
                            .splitlines()[0])
        # "qlogei", the only acquisition before the option existed, stays out: those stores resume
        assert header["identity"]["bo"].get("acquisition") == (None if acquisition == "qlogei" else "fast")
    env.close()
    from marlrefine.config import FalsifyConfig

    assert FalsifyConfig().acquisition == "fast"  # the default
    with pytest.raises(ValueError, match="acquisition must be"):
        BOFalsifier(ParamSpace(["a"], [0], [1]), acquisition="ucb")
    with pytest.raises(ValueError, match="acquisition must be"):
        with_falsify(cfg, acquisition="ucb")


def test_same_command_twice_gives_byte_identical_stores(tmp_path, shipped):
    policy, cfg = shipped
    for method in ("bo", "random", "sobol"):
        c = with_falsify(cfg, method=method, budget=24, batch=8)
        for d in ("a", "b"):
            falsify_policy(c, policy, tmp_path / method / d, progress=False)
        for spec in ("flame", "collision"):
            a = (tmp_path / method / "a" / "falsify" / f"{spec}.jsonl").read_bytes()
            b = (tmp_path / method / "b" / "falsify" / f"{spec}.jsonl").read_bytes()
            assert a == b and len(a.splitlines()) == 1 + 24  # the identity header, then the evaluations
        assert (tmp_path / method / "a" / "figures" / "falsify_flame.png").exists()


def test_resume_after_torn_write_equals_uninterrupted(tmp_path, shipped):
    policy, cfg = shipped
    c = with_falsify(cfg, method="bo", budget=32, batch=8)
    falsify_policy(c, policy, tmp_path / "full", spec_names=["flame"], progress=False)
    full = (tmp_path / "full" / "falsify" / "flame.jsonl").read_bytes()
    part = tmp_path / "part" / "falsify"
    part.mkdir(parents=True)
    lines = full.splitlines(keepends=True)
    (part / "flame.jsonl").write_bytes(b"".join(lines[:14]) + lines[14][:20])  # header, 1.6 batches, a torn line
    falsify_policy(c, policy, tmp_path / "part", spec_names=["flame"], progress=False)
    assert (part / "flame.jsonl").read_bytes() == full


def test_kill_9_mid_campaign_then_resume_equals_uninterrupted(tmp_path):
    cmd = [sys.executable, "-m", "marlrefine.cli", "falsify", "--policy", POLICY, "--config", "configs/gridworld.toml",
           "--spec", "flame", "--method", "bo", "--budget", "48", "--batch", "4", "--quiet"]
    ref = subprocess.run(cmd + ["--out", str(tmp_path / "ref")], capture_output=True, text=True)
    assert ref.returncode == 0, ref.stderr
    store = tmp_path / "killed" / "falsify" / "flame.jsonl"
    proc = subprocess.Popen(cmd + ["--out", str(tmp_path / "killed")], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    while time.time() < deadline and (not store.exists() or len(store.read_bytes().splitlines()) < 17):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(store.read_bytes().splitlines()) - 1
    assert 0 < n_before < 48, "the campaign must be killed mid-way"
    again = subprocess.run(cmd + ["--out", str(tmp_path / "killed")], capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    assert store.read_bytes() == (tmp_path / "ref" / "falsify" / "flame.jsonl").read_bytes()
    idx = [r["index"] for r in read_records(store)]
    assert idx == list(range(48))  # none lost, none repeated


def test_store_refuses_other_options(tmp_path, shipped):
    policy, cfg = shipped
    falsify_policy(with_falsify(cfg, method="random", budget=8), policy, tmp_path, ["flame"], progress=False)
    with pytest.raises(StoreError, match="method = 'random', not 'sobol'"):
        falsify_policy(with_falsify(cfg, method="sobol", budget=8), policy, tmp_path, ["flame"], progress=False)


def test_ground_truth_exact_counterexample_set(tmp_path, shipped):
    policy, cfg = shipped
    env = env_from(cfg, 64)
    truth = exhaustive_counterexamples(env, policy, specs_from(cfg))
    assert len(truth["flame"]) == 336 and len(truth["collision"]) == 53  # measured on the shipped policy
    # a random campaign with a budget above the space size evaluates every start: it finds exactly that set
    res = falsify_policy(with_falsify(cfg, method="random", budget=700, batch=64), policy, tmp_path, progress=False)
    for name, t in truth.items():
        got = {tuple(r["params"].values()) for r in res[name].violations}
        assert got == {tuple(p) for p in t.astype(int)} and res[name].evaluations == 625
    cex = json.loads((tmp_path / "counterexamples.json").read_text())
    assert len(cex) == 336 + 53 and {"spec", "params", "seed", "robustness", "violation_step", "agents",
                                     "class", "corrected_by"} <= set(cex[0])
    # every violation step / attribution is consistent with the spec scope
    assert all(c["violation_step"] >= 0 and c["agents"] for c in cex)


def test_cli_falsify_prints_table_and_rejects_unknown_spec(tmp_path, capsys):
    assert main(["falsify", "--policy", POLICY, "--config", "configs/gridworld.toml", "--method", "sobol",
                 "--budget", "16", "--out", str(tmp_path), "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "flame" in out and "collision" in out and "evals to" in out
    assert main(["falsify", "--policy", POLICY, "--spec", "nope", "--out", str(tmp_path), "--quiet"]) == 2
    assert "unknown spec 'nope'" in capsys.readouterr().err


def test_or_spec_splits_into_one_gp_per_predicate_composed_by_max():
    """A disjunction, at any depth, gives one column (GP) per predicate, composed by the spec's
    min / max tree (the recall against one GP: the slow test below, and benchmarks/disjunction.py)."""
    from marlrefine.specs import Spec, compose

    spec = Spec("either", "global", "always(a > 0 or (b > 0 and not(c > 1)))")
    assert [str(leaf) for leaf in spec.leaves] == ["always(a > 0.0)", "always(b > 0.0)", "always(not (c > 1.0))"]
    assert spec.gp_tree(3) == ("min", (("max", (0, ("min", (1, 2)))),))
    assert Spec("plain", "global", "always(a > 0 and b > 0)").gp_tree(2) is None  # no disjunction: the min
    rng = np.random.default_rng(0)
    sig = {k: rng.normal(size=(64, 30)) for k in "abc"}
    cols = spec.conjunct_robustness(sig)
    assert cols.shape == (64, 3)
    composed, exact = compose(spec.gp_tree(3), cols), spec.robustness(sig)
    assert (composed <= exact + 1e-12).all()  # max under always: a lower bound
    one_step = {k: v[:, :1] for k, v in sig.items()}  # a single step: exact
    np.testing.assert_allclose(compose(spec.gp_tree(3), spec.conjunct_robustness(one_step)), spec.robustness(one_step))
    local = Spec("lo", "local", "always(a[i] > 0 or b[i] > 0)")
    assert local.gp_tree(6) == ("min", (("max", (0, 3)), ("max", (1, 4)), ("max", (2, 5))))  # per agent


@pytest.mark.slow
def test_bo_recall_on_an_or_spec_per_predicate_gps_against_one_gp():
    """BO on the split finds about as many violations of an ``or`` spec as one GP on the composed
    value, and far more than random (benchmarks/disjunction.py measures more seeds)."""
    from marlrefine.specs import Spec

    either = Spec("either", "global", "always(a > 0 or b > 0)")

    def leaves(x):  # violated where a ridge near x0 = 0.85 meets x1 above a wavy line
        return np.stack([np.abs(x[:, 0] - 0.85) - 0.08, 0.75 - x[:, 1] + 0.3 * np.sin(6 * x[:, 0])], 1)

    space = ParamSpace(["x0", "x1"], [0, 0], [1, 1])
    found = {"split": 0, "one": 0, "random": 0}
    for seed in (0, 1):
        for mode in found:
            kw = {"composition": either.gp_tree} if mode == "split" else {}
            if mode == "random":
                f = make_falsifier("random", space, seed=seed)
            else:
                f = make_falsifier("bo", space, seed=seed, initial=8, candidates=1024, exclusion_radius=0.03, **kw)
            for _ in range(10):
                x = f.ask(4)
                y = leaves(x)
                f.tell(x, y if mode == "split" else y.max(1)[:, None], y.max(1) < 0)
            found[mode] += int(f.violated.sum())
    assert found["split"] >= 0.8 * found["one"] and found["split"] > 3 * found["random"], found


@pytest.mark.parametrize("acquisition", ["fast", "qlogei"])
def test_a_resumed_campaign_continues_as_the_uninterrupted_one(tmp_path, shipped, acquisition):
    """Stopped after 4 batches and resumed from its store, a BO campaign on the grid world writes
    the bytes of the uninterrupted one. The fast acquisition warm-starts each GP fit from the last,
    so the resumed campaign asks for every stored batch again before telling it
    (Falsifier.history_dependent); without that the fast stores differ."""
    policy, cfg = shipped
    c = with_falsify(cfg, method="bo", batch=4, acquisition=acquisition)
    falsify_policy(with_falsify(c, budget=48), policy, tmp_path / "whole", ["flame"], progress=False)
    falsify_policy(with_falsify(c, budget=16), policy, tmp_path / "resumed", ["flame"], progress=False)
    falsify_policy(with_falsify(c, budget=48), policy, tmp_path / "resumed", ["flame"], progress=False)
    whole, resumed = ((tmp_path / d / "falsify" / "flame.jsonl").read_bytes() for d in ("whole", "resumed"))
    assert resumed == whole and len(whole.splitlines()) == 1 + 48
    assert make_falsifier("bo", env_from(cfg, 1).param_space, 0, acquisition=acquisition).history_dependent == (
        acquisition == "fast")


def test_campaigns_run_together_write_the_stores_they_write_alone(tmp_path, shipped):
    """run_campaigns_together (every spec's batch in one rollout, what falsify and run do) gives
    each spec the bytes run_campaign gives it alone in an env of its own batch width."""
    from marlrefine.falsification import open_campaign
    from marlrefine.falsify.campaign import run_campaign, run_campaigns_together
    from marlrefine.parallel import LocalEvaluator

    policy, cfg = shipped
    specs = specs_from(cfg)
    identity = {"method": "bo", "seed": 2, "batch": 4, "deterministic": True, "policy": "p", "env": {"id": "grid"}}
    options = with_falsify(cfg, acquisition="fast").falsify.bo_options()
    for side in ("alone", "together"):
        (tmp_path / side / "falsify").mkdir(parents=True)
        env = env_from(cfg, 4 if side == "alone" else 4 * len(specs))
        campaigns = [open_campaign(s, env.param_space, tmp_path / side, identity, 18, options) for s in specs]
        if side == "alone":
            for spec, campaign in zip(specs, campaigns, strict=True):
                run_campaign(LocalEvaluator(env, policy, spec), campaign)
        else:
            run_campaigns_together(env, policy, campaigns)
    for spec in specs:
        alone = (tmp_path / "alone" / "falsify" / f"{spec.name}.jsonl").read_bytes()
        assert alone == (tmp_path / "together" / "falsify" / f"{spec.name}.jsonl").read_bytes()
        assert len(alone.splitlines()) == 1 + 18  # the last batch holds 2
