"""`marlrefine explain`: failure modes as boxes of the parameter space, exact on the grid world
(every valid start is the held-back set), one-line errors, and "no failure mode" on a clean run."""

import json
import shutil

import numpy as np
import pytest

from conftest import POLICY, grid_config, grid_data, one_line_error, write_config
from marlrefine.cli import main
from marlrefine.experiment import evaluate_policy
from marlrefine.explain import Rule, box_space, fit_rules, run_evaluations
from marlrefine.rl.checkpoint import load_checkpoint


@pytest.fixture(scope="module")
def explained(tmp_path_factory):
    root = tmp_path_factory.mktemp("explain")
    config = write_config(root / "grid.toml", grid_data(certify={"enabled": False}))
    assert main(["run", config, "--out", str(root / "run"), "--quiet"]) == 0
    assert main(["explain", str(root / "run"), "--quiet"]) == 0
    return root / "run", json.loads((root / "run" / "explain.json").read_text())


def test_grid_rules_are_scored_against_every_start_exactly(explained):
    run, out = explained
    cfg = grid_config()
    space = cfg.probe_env.param_space
    points = space.enumerate()
    old = load_checkpoint(POLICY)[0]
    final = load_checkpoint(run / "policies" / "final")[0]
    truth = evaluate_policy(cfg, old, params=points, specs=None)
    after = evaluate_policy(cfg, final, params=points, specs=None)
    assert out["specs"]["flame"]["rules"], "the grid world's flame spec has failure modes"
    for spec, s in out["specs"].items():
        bad, bad_after = truth.specs[spec].violated, after.specs[spec].violated
        for r in s["rules"]:
            rule = Rule(spec, {k: tuple(v) for k, v in r["bounds"].items()}, 0, 0, None, None, "")
            inside = rule.contains(space, points)
            assert r["held_back"] == "exhaustive"
            assert r["volume"] == pytest.approx(inside.mean())
            assert r["precision"] == pytest.approx((inside & bad).sum() / inside.sum())
            assert r["recall"] == pytest.approx((inside & bad).sum() / bad.sum())
            for name, ref in (("old", bad), ("final", bad_after)):  # every valid start of the box
                rate = r["rates"][name]
                assert rate["method"] == "exact" and rate["n"] == inside.sum()
                assert rate["p"] == rate["low"] == rate["high"] == pytest.approx((inside & ref).sum() / inside.sum())
            assert r["rule"].startswith(f"{spec} when ")
    report = (run / "report.md").read_text()
    assert "## Failure modes" in report and (run / "figures" / "explain_flame.png").stat().st_size > 0


def test_a_tree_recovers_a_planted_corner():
    from marlrefine.envs.base import ParamSpace
    from marlrefine.explain import Evaluations

    space = ParamSpace(["offset", "speed", "gap"], [0, 0, 1], [5, 1, 3])
    p = space.sample(4000, np.random.default_rng(0))
    bad = (p[:, 0] >= 4.5) & (p[:, 1] >= 0.8)  # the CACC-like corner, 4 % of the box
    rules = fit_rules(space, "collision", Evaluations(p, bad, np.ones(len(p)), np.full(len(p), "campaign")))
    top = rules[0]
    assert set(top.bounds) == {"offset", "speed"} and top.failures_share > 0.95
    assert top.bounds["offset"][0] == pytest.approx(4.5, abs=0.05)
    assert top.bounds["speed"][0] == pytest.approx(0.8, abs=0.02)
    assert top.text(space).startswith("collision when offset ≥ 4.5")
    assert box_space(space, top).low[0] == pytest.approx(top.bounds["offset"][0])


def test_importance_weights_are_normalised_and_only_the_final_stage_counts(explained, tmp_path):
    run, _ = explained
    names = grid_config().probe_env.param_space.names
    ev = run_evaluations(run, "flame", names)
    assert set(ev.source) == {"campaign"} and (ev.weights == 1).all()
    assert len(ev.params) == len((run / "falsify" / "flame.jsonl").read_text().splitlines()) - 1


def test_a_run_without_failures_has_no_failure_mode(tmp_path, capsys):
    data = grid_data(specs=[{"name": "lenient", "scope": "local", "formula": "always(reward[i] + 100 >= 0)"}],
                     certify={"enabled": False})
    config = write_config(tmp_path / "lenient.toml", data)
    assert main(["run", config, "--out", str(tmp_path / "run"), "--quiet"]) == 0
    capsys.readouterr()
    assert main(["explain", str(tmp_path / "run"), "--quiet"]) == 0
    assert "no failure mode to explain" in capsys.readouterr().out


def test_bad_input_is_one_line(explained, tmp_path, capsys):
    run, _ = explained
    one_line_error(capsys, ["explain", str(tmp_path)], "no falsify/ or certify/")
    one_line_error(capsys, ["explain", str(run), "--samples", "0"], "--samples")
    one_line_error(capsys, ["explain", str(run), "--samples", "1000000000"], "at most")
    bare = tmp_path / "bare"
    shutil.copytree(run / "falsify", bare / "falsify")
    one_line_error(capsys, ["explain", str(bare)], "config.toml")
    one_line_error(capsys, ["explain", str(run), "--policy", str(tmp_path / "missing")], "missing")
