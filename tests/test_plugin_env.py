"""Your own env: an ``[env] factory`` module outside the package through the CLI, the unknown-env
error, and ``check_vec_env`` catching each callback mistake with one line."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from marlrefine.cli import main
from marlrefine.envs import EnvError, make_env
from marlrefine.envs.base import ParamSpace
from marlrefine.envs.check import EnvCheckError, check_vec_env
from marlrefine.envs.pettingzoo import ParallelEnvVec

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def plugin_dir(tmp_path, monkeypatch):
    """examples/custom_env.py and carts.toml copied to a directory outside the package, made the cwd."""
    for name in ("custom_env.py", "carts.toml"):
        shutil.copy(ROOT / "examples" / name, tmp_path / name)
    monkeypatch.chdir(tmp_path)
    return tmp_path


def test_factory_env_runs_train_falsify_and_run_from_the_cli(plugin_dir, capsys):
    assert main(["check-env", "carts.toml"]) == 0
    assert "keeps the VecEnv contract" in capsys.readouterr().out
    assert main(["train", "carts.toml", "--out", "pol", "--iterations", "2"]) == 0
    meta = json.loads((plugin_dir / "pol" / "meta.json").read_text())
    assert meta["config"]["env"]["factory"] == "custom_env:make_carts"  # what reproduces it
    assert main(["falsify", "--policy", "pol", "--config", "carts.toml", "--budget", "16", "--out", "fals"]) == 0
    records = (plugin_dir / "fals" / "falsify" / "apart.jsonl").read_text().splitlines()
    assert len(records) == 1 + 16  # the identity header and 16 evaluations
    run_toml = (plugin_dir / "carts.toml").read_text().replace("[loop]", '[run]\npolicy = "pol"\n\n[loop]')
    (plugin_dir / "run.toml").write_text(run_toml)
    with pytest.warns(RuntimeWarning, match="does not render"):
        assert main(["run", "run.toml", "--out", "run"]) == 0
    metrics = json.loads((plugin_dir / "run" / "metrics.json").read_text())
    assert metrics["env"] == "carts" and metrics["baselines"] == {}  # off by default
    assert main(["baselines", "run", "--quiet"]) == 0  # Fig. 5 added to the finished run
    assert "Baselines (paper Fig. 5)" in (plugin_dir / "run" / "report.md").read_text()
    metrics = json.loads((plugin_dir / "run" / "metrics.json").read_text())
    assert metrics["baselines"]["A"]["init"] == "fresh"
    assert {"corrected_pct", "corrected_pct_all"} <= set(metrics["baselines"]["C"])
    assert metrics["first_pass"]["distance"]["normalised"]["n"] == metrics["first_pass"]["distance"]["n"]


def test_unknown_env_and_bad_factories_name_the_way_out(plugin_dir):
    with pytest.raises(EnvError, match=r"unknown env 'nope'.*\[env\] factory.*entry point"):
        make_env("nope", 1)
    with pytest.raises(EnvError, match="must be 'package.module:function'"):
        make_env("carts", 1, factory="custom_env.make_carts")
    with pytest.raises(EnvError, match="cannot import 'no_such_module'"):
        make_env("carts", 1, factory="no_such_module:make")
    with pytest.raises(EnvError, match="has no function 'missing'"):
        make_env("carts", 1, factory="custom_env:missing")
    (plugin_dir / "bad_env.py").write_text("def make(num_envs):\n    return [num_envs]\n\n"
                                           "def broken(num_envs):\n    raise RuntimeError('no simulator')\n")
    with pytest.raises(EnvError, match="returned list, not a VecEnv"):
        make_env("carts", 1, factory="bad_env:make")
    with pytest.raises(EnvError, match="factory 'bad_env:broken' failed: RuntimeError: no simulator"):
        make_env("carts", 1, factory="bad_env:broken")
    assert main(["check-env", "carts.toml", "--copies", "2"]) == 0


def carts(**overrides):
    """The example's Carts env as a ParallelEnvVec, with one callback replaced."""
    import sys
    sys.path.insert(0, str(ROOT / "examples"))
    try:
        import custom_env
    finally:
        sys.path.remove(str(ROOT / "examples"))
    kwargs = dict(num_envs=4, horizon=20, env_id="carts", param_space=ParamSpace(["x0", "x1"], [0.0, 0.4], [1.0, 3.0]),
                  set_params=custom_env.set_start, signals=custom_env.cart_signals,
                  signal_shapes={"x": "agent", "dist": "pair"})
    kwargs.update(overrides)
    return ParallelEnvVec(custom_env.Carts, **kwargs), custom_env


def test_checker_passes_the_example_and_each_mistake_gets_one_line():
    env, mod = carts()
    assert check_vec_env(env) == ["spaces", "shapes", "params", "determinism", "snapshot/restore"]
    # a scalar declared 'agent'
    scalar = lambda e: {"x": float(e.x[0]), "dist": mod.cart_signals(e)["dist"]}  # noqa: E731
    with pytest.raises(EnvError, match=r"signal 'x' has shape \(\) but its signal_shapes kind needs \(2,\)"):
        carts(signals=scalar)[0].reset(seed=0)
    # a per-agent array declared 'pair'
    with pytest.raises(EnvError, match=r"signal 'x' has shape \(2,\) but its signal_shapes kind needs \(2, 2\)"):
        carts(signal_shapes={"x": "pair", "dist": "pair"})[0].reset(seed=0)
    # a typo in signal_shapes
    with pytest.raises(EnvError, match=r"signal_shapes\['x'\] is 'agents'; use one of 'global', 'agent', 'pair'"):
        carts(signal_shapes={"x": "agents", "dist": "pair"})
    # set_params that edits the simulator but returns None: reset's observations are stale
    def silent(e, params):
        e.x = np.array(params, dtype=float)

    with pytest.raises(EnvCheckError, match="observations are stale.*must return the fresh observations"):
        check_vec_env(carts(set_params=silent)[0])
    # randomness not drawn from the seed
    rng = np.random.default_rng()

    def noisy(e):
        return {**mod.cart_signals(e), "x": e.x + rng.normal(size=2)}

    with pytest.raises(EnvCheckError, match="not deterministic.*signal 'x'"):
        check_vec_env(carts(signals=noisy)[0])


@pytest.mark.slow
def test_python_api_example_runs(tmp_path):
    """examples/python_api.py (README "Python API"), shortened with QUICK=1."""
    import os
    import subprocess
    import sys

    env = {**os.environ, "QUICK": "1", "OMP_NUM_THREADS": "1"}
    done = subprocess.run([sys.executable, str(ROOT / "examples" / "python_api.py"), str(tmp_path / "api")], cwd=ROOT,
                          env=env, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-2000:]
    lines = done.stdout.splitlines()
    assert lines[0].startswith("trained: return") and lines[2].startswith("counterexamples:")
    assert lines[3].startswith("classes:") and "normalised" in lines[3]
    assert (tmp_path / "api" / "run" / "report.md").exists()


def test_black_box_callable_is_falsified_like_the_cli_and_refinement_says_it_needs_a_checkpoint(tmp_path, capsys):
    """falsification.falsify on a plain function: the same store format as the CLI, seeded, resumable."""
    from marlrefine.falsification import falsify
    from marlrefine.falsify.store import read_records
    from marlrefine.specs import Spec

    env, _ = carts(num_envs=8)
    apart = Spec("apart", "mutual", "always(dist[i,j] > 0.5)")

    def drive(obs):  # full speed while behind x = 5, then slow: the cart behind catches up from some starts
        return np.where(obs[..., :1] < 5.0, 1.0, 0.2).astype(np.float32)  # (B, M, 1)

    res = falsify(drive, env, apart, out=tmp_path / "bb", budget=24, batch=8, seed=3, progress=False,
                  candidates=256)
    recs = read_records(tmp_path / "bb" / "falsify" / "apart.jsonl")
    assert len(recs) == 24 and res["apart"].evaluations == 24
    cex = json.loads((tmp_path / "bb" / "counterexamples.json").read_text())
    assert len(cex) >= 1 and all(c["spec"] == "apart" for c in cex)
    again = falsify(drive, env, apart, out=tmp_path / "bb2", budget=24, batch=8, seed=3, progress=False,
                    candidates=256)
    assert [r["params"] for r in again["apart"].records] == [r["params"] for r in recs]  # seeded
    with pytest.raises(EnvError, match=r"returned actions of shape \(8, 2\)"):
        falsify(lambda obs: obs[..., 0], env, apart, out=tmp_path / "bad", budget=8, progress=False)
    assert main(["refine", "--run", str(tmp_path / "bb")]) == 2
    assert "black-box policy; refinement changes a policy's weights" in capsys.readouterr().err
