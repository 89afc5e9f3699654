"""``marlrefine certify``: exact rates on the grid world, Monte Carlo and importance-sampling
intervals against them, unbiased weights, reproducible and kill-safe stores, error paths."""

import json

import numpy as np
import pytest

from conftest import POLICY, grid_config, one_line_error
from marlrefine.builders import env_from, specs_from
from marlrefine.certify.campaign import certify_policy
from marlrefine.certify.estimate import Proposal, clopper_pearson, cross_entropy_fit, weighted_interval
from marlrefine.cli import main
from marlrefine.config import CertifyConfig
from marlrefine.envs.gridworld import solve_gridworld
from marlrefine.errors import ConfigError
from marlrefine.experiment import evaluate_policy
from marlrefine.rl.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def grid():
    cfg = grid_config()
    policy = load_checkpoint(POLICY)[0]
    ev = evaluate_policy(cfg, policy, params=env_from(cfg, 1).param_space.enumerate())
    truth = {name: float(v.mean()) for name, v in ev.violated.items()}
    truth["any"] = float(np.any(list(ev.violated.values()), axis=0).mean())
    # the floor from the exact solver, not from rollouts: the starts where a spec fails at s_0
    truth["floor"] = float((solve_gridworld(specs_from(cfg)).label == "irrecoverable").mean())
    return cfg, policy, truth


def test_exact_enumerates_every_start(grid, tmp_path):
    cfg, policy, truth = grid
    cert = certify_policy(cfg, policy, tmp_path, CertifyConfig(method="auto"), progress=False)
    for name, p in truth.items():
        c = cert[name]
        assert c["method"] == "exact" and c["rollouts"] == 625 and c["p"] == c["low"] == c["high"] == p
    assert json.loads((tmp_path / "certificate.json").read_text()) == cert
    assert cert["floor"]["violations"] == 73  # the paper layout's irrecoverable starts


def test_the_floor_is_the_boxs_not_the_policys(grid, tmp_path):
    """Two different policies get the same floor on the same draws (uniform MC), and it lies
    within the any-spec rate; a spec may not be named like a certificate row."""
    cfg, policy, truth = grid
    other = load_checkpoint("policies/gridworld_b")[0]  # another layout's policy: same shapes
    settings = CertifyConfig(method="mc", samples=200, seed=3)
    a = certify_policy(cfg, policy, tmp_path / "a", settings, progress=False)
    b = certify_policy(cfg, other, tmp_path / "b", settings, progress=False)
    assert a["floor"] == b["floor"] and a["flame"] != b["flame"]  # the same draws, other outcomes
    assert a["floor"]["low"] <= truth["floor"] <= a["floor"]["high"] and a["floor"]["p"] <= a["any"]["p"]
    with pytest.raises(ConfigError, match="spec name 'floor' is reserved"):
        grid_config(specs=[{"name": "floor", "scope": "local", "formula": "always(reward[i] + 2 >= 0)"}])


@pytest.mark.parametrize("method", ["mc", "is"])
def test_intervals_cover_the_exact_rate(grid, tmp_path, method):
    """Over 20 seeds, each 95 % interval of 400 rollouts should cover the exact rate about 95 %
    of the time; at least 17 of 20 per target (a binomial(20, 0.95) falls below 17 in 1.6 % of runs)."""
    cfg, policy, truth = grid
    covered = {name: 0 for name in truth}
    for seed in range(20):
        cert = certify_policy(cfg, policy, tmp_path / f"s{seed}", CertifyConfig(method=method, samples=400, seed=seed),
                              progress=False)
        for name, p in truth.items():
            covered[name] += cert[name]["low"] <= p <= cert[name]["high"]
            assert cert[name]["rollouts"] == 400 and cert[name]["method"] == method
    assert all(k >= 17 for k in covered.values()), covered


def test_importance_weights_are_unbiased_under_the_uniform_prior():
    """E_q[p/q] = 1 for the defensive mixture (p = 1 on the unit cube), and the CE fit moves the
    proposal onto the low-robustness corner."""
    rng = np.random.default_rng(0)
    q = Proposal(np.array([0.9, 0.2]), np.array([0.05, 0.1]))
    u = q.sample(40_000, rng)
    assert ((u >= 0) & (u <= 1)).all()
    assert abs((1.0 / q.density(u)).mean() - 1.0) < 0.03
    # the density integrates to 1 over the cube (plain Monte Carlo under the uniform)
    assert abs(q.density(rng.random((200_000, 2))).mean() - 1.0) < 0.02
    x = rng.random((500, 2))
    fit = cross_entropy_fit(x, 1.5 - x[:, 0] + x[:, 1], np.ones(500))  # no violation: the 10 % lowest, x0 high, x1 low
    assert fit.mu[0] > 0.7 and fit.mu[1] < 0.3


def test_clopper_pearson_is_exact_at_the_ends():
    assert clopper_pearson(0, 10)[0] == 0.0 and clopper_pearson(10, 10)[1] == 1.0
    low, high = clopper_pearson(5, 100)
    assert 0.016 < low < 0.017 and 0.112 < high < 0.113  # the textbook 95 % interval for 5/100


def test_weighted_estimate_stays_a_probability_where_nearly_every_start_fails():
    # importance weights above 1 on violations (a proposal thinner than the prior there) make the
    # unbiased mean exceed 1; the reported estimate is clipped into its interval, inside [0, 1]
    weights = np.array([1.25] * 9 + [0.25])
    hits = np.ones(10, dtype=bool)
    p, low, high = weighted_interval(weights, hits)
    assert np.mean(weights) > 1 and 0.0 <= low <= p <= high <= 1.0 and p == 1.0
    p, low, high = weighted_interval(np.full(10, 1.5), hits)  # no spread: low would be 1.5 too
    assert (p, low, high) == (1.0, 1.0, 1.0)
    assert weighted_interval(np.array([0.5, 1.5]), np.array([True, False]))[0] == 0.25


def test_a_killed_certification_resumes_to_the_same_bytes(grid, tmp_path):
    cfg, policy, _ = grid
    settings = CertifyConfig(method="is", samples=300, seed=3, batch=16)
    whole = certify_policy(cfg, policy, tmp_path / "whole", settings, progress=False)
    store = tmp_path / "whole" / "certify" / "rollouts.jsonl"
    lines = store.read_bytes().splitlines(keepends=True)
    cut = tmp_path / "cut"
    (cut / "certify").mkdir(parents=True)
    # killed mid-batch in the second stage, with a torn last line
    (cut / "certify" / "rollouts.jsonl").write_bytes(b"".join(lines[:1 + 130]) + lines[131][:40])
    again = certify_policy(cfg, policy, cut, settings, progress=False)
    assert again == whole
    assert (cut / "certify" / "rollouts.jsonl").read_bytes() == store.read_bytes()
    assert (cut / "certificate.json").read_bytes() == (tmp_path / "whole" / "certificate.json").read_bytes()
    records = [json.loads(x) for x in lines[1:]]
    stages = sorted({r["stage"] for r in records})
    assert all(r["weight"] > 0 for r in records) and stages == list(range(len(stages))) and len(stages) > 2
    assert {r["chain"] for r in records if r["stage"] == stages[-1]} == {-1}  # the final stage


def test_certify_cli_table_and_errors(tmp_path, capsys):
    assert main(["certify", "--policy", POLICY, "--method", "mc", "--samples", "64", "--out", str(tmp_path / "c"),
                 "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "collision" in out and "any" in out and "64" in out and "floor: the share of the box" in out
    cert = json.loads((tmp_path / "c" / "certificate.json").read_text())
    assert set(cert) == {"flame", "collision", "any", "floor"} and cert["any"]["method"] == "mc"
    one_line_error(capsys, ["certify", "--policy", POLICY, "--method", "is", "--samples", "100",
                            "--out", str(tmp_path / "c")], "made with method = 'mc'")
    one_line_error(capsys, ["certify", "--policy", POLICY, "--method", "is", "--samples", "5",
                            "--out", str(tmp_path / "d")], "too few for importance sampling")
    one_line_error(capsys, ["certify", "--policy", POLICY, "--samples", "0", "--out", str(tmp_path / "e")],
                   "--samples must be >= 1")
    one_line_error(capsys, ["certify", "--policy", str(tmp_path / "nope"), "--out", str(tmp_path / "f")], "nope")


def test_exact_needs_a_finite_space(tmp_path, capsys):
    one_line_error(capsys, ["certify", "--policy", "policies/cacc", "--method", "exact", "--out", str(tmp_path)],
                   "needs a finite parameter space")


def test_sequential_mc_stops_when_the_interval_separates_or_the_budget_is_spent(grid, tmp_path, capsys):
    from marlrefine.certify.campaign import Sequential

    cfg, policy, truth = grid  # π_old's exact P(any) is 0.587
    settings = CertifyConfig(method="mc", samples=50)
    easy = certify_policy(cfg, policy, tmp_path / "easy", settings, progress=False, sequential=Sequential(0.95, 200))
    assert easy["sequential"]["stopped"] == "separated" and easy["sequential"]["stages"] == 1
    assert easy["any"]["rollouts"] == 50 and easy["any"]["level"] == pytest.approx(1 - 0.05 / 4)
    assert easy["any"]["high"] < 0.95 and easy["any"]["high"] > clopper_pearson(easy["any"]["violations"], 50)[1]
    hard = certify_policy(cfg, policy, tmp_path / "hard", settings, progress=False, sequential=Sequential(0.01, 200))
    assert hard["sequential"] == {"below": 0.01, "max_samples": 200, "stages": 4, "looks": 4,
                                  "level": pytest.approx(0.9875), "stopped": "max_samples"}
    assert hard["any"]["rollouts"] == hard["any"]["estimated_from"] == 200
    assert hard["any"]["low"] <= truth["any"] <= hard["any"]["high"]
    lines = (tmp_path / "hard" / "certify" / "rollouts.jsonl").read_text().splitlines()
    assert len(lines) == 1 + 200 and {json.loads(x)["stage"] for x in lines[1:]} == {0, 1, 2, 3}
    # the first stage is the same draws as the easy run's: stages come from their own seeded streams
    first = [json.loads(x)["params"] for x in lines[1:51]]
    easy_lines = (tmp_path / "easy" / "certify" / "rollouts.jsonl").read_text().splitlines()[1:]
    assert first == [json.loads(x)["params"] for x in easy_lines]
    again = certify_policy(cfg, policy, tmp_path / "hard", settings, progress=False, sequential=Sequential(0.01, 200))
    assert again == hard  # resumed from the store, nothing rolled out again
    one_line_error(capsys, ["certify", "--policy", POLICY, "--method", "auto", "--below", "0.1", "--max-samples",
                            "100", "--out", str(tmp_path / "x")], "needs method 'mc'")
    one_line_error(capsys, ["certify", "--policy", POLICY, "--method", "mc", "--below", "0.1", "--out",
                            str(tmp_path / "y")], "go together")
    assert main(["certify", "--policy", POLICY, "--method", "mc", "--samples", "50", "--below", "0.95",
                 "--max-samples", "200", "--quiet", "--out", str(tmp_path / "cli")]) == 0
    assert "sequential: separated" in capsys.readouterr().out
