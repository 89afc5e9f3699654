"""The parallel backends: local and Ray give byte-identical stores for any number of workers;
sweeps run, resume and aggregate; a worker process killed mid-task is retried and the store
stays consistent."""

import dataclasses
import json
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from marlrefine.builders import env_from, specs_from
from marlrefine.config import ConfigError, ParallelConfig, load_config
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.store import read_records
from marlrefine.parallel import map_tasks
from marlrefine.rl.checkpoint import save_checkpoint
from marlrefine.sweep import aggregate, run_sweep

# Only the tests that take the ray_cluster fixture need the ray extra; the local backend's
# tests run without it.
RAY_MISSING = "the ray backend needs the ray extra: pip install -e '.[ray]'"


@pytest.fixture(scope="module")
def ray_cluster(tmp_path_factory):
    """A local 2-CPU Ray cluster for this module, its files under the test's tmp path."""
    ray = pytest.importorskip("ray", reason=RAY_MISSING)
    from marlrefine.parallel import ensure_ray

    temp = tmp_path_factory.mktemp("ray")
    ensure_ray(ParallelConfig("ray", 2), num_cpus=2, temp_dir=str(temp))
    yield
    ray.shutdown()


def small(env_id, method="random", budget=10, batch=5, **falsify):
    cfg = load_config(f"configs/{env_id}.toml")
    env_opts = {**cfg.env.options, "n_workers": 1} if "n_workers" in cfg.env.options else cfg.env.options
    return dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options=env_opts),
                               falsify=dataclasses.replace(cfg.falsify, method=method, budget=budget, batch=batch,
                                                           **falsify))


def fresh_policy(cfg, directory=None):
    policy, critic = new_networks(architecture_for(env_from(cfg, 1), cfg), 0)
    if directory is not None:
        save_checkpoint(directory, policy, critic, {"env": {"id": cfg.env.id, "options": cfg.env.options},
                                                    "config": cfg.to_dict(), "command": "test"})
    return policy


@pytest.mark.parametrize("env_id,method", [("gridworld", "bo"), ("cacc", "random"), ("multiwalker", "random")])
def test_local_and_ray_stores_are_byte_identical(env_id, method, ray_cluster, tmp_path):
    cfg = small(env_id, method, budget=10 if method == "random" else 12, batch=5, **(
        {"initial": 5, "candidates": 256, "mc_samples": 16} if method == "bo" else {}))
    policy = fresh_policy(cfg)
    spec = cfg.specs[-1].name
    stores = {}
    for name, parallel in (("local", ParallelConfig()), ("ray1", ParallelConfig("ray", 1)),
                           ("ray2", ParallelConfig("ray", 2))):
        run = tmp_path / name
        falsify_policy(dataclasses.replace(cfg, parallel=parallel), policy, run, [spec], progress=False, plots=False)
        stores[name] = (run / "falsify" / f"{spec}.jsonl").read_bytes()
    assert len(stores["local"].splitlines()) == 1 + cfg.falsify.budget  # header + evaluations
    assert stores["ray1"] == stores["local"] and stores["ray2"] == stores["local"]


def test_sweep_runs_resumes_and_aggregates(tmp_path):
    cfg = small("gridworld", budget=8, batch=4)
    fresh_policy(cfg, tmp_path / "policy")
    agg = run_sweep(cfg, str(tmp_path / "policy"), tmp_path / "sweep", seeds=3, methods=("random", "sobol"),
                    progress=False)
    assert agg["tasks"] == {"done": 3 * 2 * len(cfg.specs), "failed": 0}
    rows = [json.loads(p.read_text()) for p in (tmp_path / "sweep").glob("falsify/*/*/seed*/result.json")]
    assert len(rows) == 12
    for method in ("random", "sobol"):
        for spec in (s.name for s in cfg.specs):
            a = agg["falsify"][method][spec]
            mine = [r["distinct"] for r in rows if r["method"] == method and r["spec"] == spec]
            assert a["seeds"] == 3 and a["distinct"]["mean"] == pytest.approx(np.mean(mine))
            assert a["falsification_rate"] == np.mean([r["violations"] > 0 for r in rows
                                                       if r["method"] == method and r["spec"] == spec])
    for f in ("sweep.json", "sweep.md", "sweep.png"):
        assert (tmp_path / "sweep" / f).stat().st_size > 0
    # a re-run skips every finished task: the stores are not touched
    store = next((tmp_path / "sweep").glob("falsify/random/*/seed0/falsify/*.jsonl"))
    before = store.stat().st_mtime_ns
    again = run_sweep(cfg, str(tmp_path / "policy"), tmp_path / "sweep", seeds=3, methods=("random", "sobol"),
                      progress=False)
    assert store.stat().st_mtime_ns == before and again["falsify"] == agg["falsify"]


def test_sweep_bad_input_is_one_line(tmp_path):
    cfg = small("gridworld")
    with pytest.raises(ConfigError, match="unknown method 'cmaes'"):
        run_sweep(cfg, str(tmp_path), tmp_path / "s", methods=("cmaes",), progress=False)
    with pytest.raises(ConfigError, match="has no meta.json"):
        run_sweep(cfg, str(tmp_path / "nothing"), tmp_path / "s", progress=False)
    with pytest.raises(ConfigError, match="unknown spec"):
        run_sweep(cfg, str(tmp_path), tmp_path / "s", specs=("nope",), progress=False)


def test_aggregate_refinement_columns():
    runs = {f"refine/seed{k}": {"kind": "refine", "seed": k, "distance": 1.0 + k, "return_kept": 0.9,
                                "corrected": {"A": 10.0 * k, "C": 100.0},
                                "specs": {"collision": {"found": 4 + k, "after_type1": 1, "after_type2": 0,
                                                        "irrecoverable": 0, "retest_found": 0}},
                                "clean": k < 2, "refinement_rounds": k + 1}
            for k in range(3)}
    agg = aggregate(runs)["refine"]
    assert agg["seeds"] == 3 and agg["specs"]["collision"]["found"]["mean"] == 5.0
    assert agg["distance"]["median"] == 2.0 and agg["corrected"]["A"]["mean"] == 10.0
    assert agg["clean"] == 2 and agg["rounds_to_clean"]["mean"] == 1.5  # seed 2 never came back clean


def test_map_tasks_local_reports_failures_and_keeps_going():
    def task(x):
        if x == 1:
            raise ValueError("bad x")
        return {"x": x}

    out = map_tasks(task, [(str(k), {"x": k}) for k in range(3)], ParallelConfig())
    assert out["0"] == {"x": 0} and out["2"] == {"x": 2} and "bad x" in out["1"].error


def test_a_killed_sweep_worker_is_retried_and_the_store_stays_consistent(ray_cluster, tmp_path):
    """SIGKILL the Ray worker process of a running campaign; Ray reruns the task, which resumes
    from the store: every evaluation once, and the same bytes as an uninterrupted local run."""
    cfg = small("cacc", budget=60, batch=2)
    fresh_policy(cfg, tmp_path / "policy")
    spec = cfg.specs[-1].name
    key = f"falsify/random/{spec}/seed0"
    store = tmp_path / "ray" / key / "falsify" / f"{spec}.jsonl"
    pid_file = tmp_path / "ray" / key / "worker.pid"
    result = {}
    sweep = threading.Thread(target=lambda: result.update(run_sweep(
        cfg, str(tmp_path / "policy"), tmp_path / "ray", seeds=1, methods=("random",), specs=(spec,),
        parallel=ParallelConfig("ray", 1), progress=False)))
    sweep.start()
    deadline = time.time() + 300  # liveness bounds, not timings: a loaded 2-core machine needs minutes
    while time.time() < deadline and not (store.exists() and len(store.read_bytes().splitlines()) >= 6):
        time.sleep(0.05)
    assert store.exists(), "the campaign never started writing"
    first_pid = int(pid_file.read_text())
    os.kill(first_pid, signal.SIGKILL)
    sweep.join(timeout=900)  # Ray restarts the worker and reruns the task (over 300 s once, with 3 jobs on 2 cores)
    assert not sweep.is_alive() and result["tasks"] == {"done": 1, "failed": 0}
    assert int(pid_file.read_text()) != first_pid  # a new worker process ran the retry
    records = read_records(store)
    assert [r["index"] for r in records] == list(range(60))  # nothing lost, nothing twice
    run_sweep(cfg, str(tmp_path / "policy"), tmp_path / "local", seeds=1, methods=("random",), specs=(spec,),
              progress=False)
    assert store.read_bytes() == (tmp_path / "local" / key / "falsify" / f"{spec}.jsonl").read_bytes()


def test_a_killed_rollout_actor_is_restarted_and_the_campaign_unchanged(ray_cluster, tmp_path):
    """SIGKILL one Ray rollout actor mid-campaign: Ray restarts it and retries its chunk; the
    store equals the local one (an evaluation is a pure function of params and seed)."""
    from marlrefine.falsify import make_falsifier
    from marlrefine.falsify.campaign import Campaign, run_campaign
    from marlrefine.falsify.store import EvaluationStore
    from marlrefine.parallel import LocalEvaluator, RayEvaluator

    cfg = small("cacc", budget=40, batch=4)
    policy = fresh_policy(cfg)
    spec = specs_from(cfg)[-1]
    stores = {}
    for name in ("local", "ray"):
        store = EvaluationStore(tmp_path / f"{name}.jsonl", {"test": 1})
        falsifier = make_falsifier("random", env_from(cfg, 1).param_space, 0)
        if name == "local":
            run_campaign(LocalEvaluator(env_from(cfg, 4), policy, spec), Campaign(spec, falsifier, store, 40, 4, 0))
        else:
            ev = RayEvaluator(cfg, policy, spec, 4, workers=2)
            import ray

            pid = ray.get(ev.actors[1].pid.remote())
            killed = []

            def kill_once(res):
                if res.evaluations >= 12 and not killed:
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)

            run_campaign(ev, Campaign(spec, falsifier, store, 40, 4, 0), on_batch=kill_once)
            assert killed and ray.get(ev.actors[1].pid.remote()) != pid  # restarted in a new process
            ev.close()
        stores[name] = store.path.read_bytes()
    assert stores["ray"] == stores["local"]


def test_cli_sweep_prints_the_table_and_bad_flags_are_one_line(tmp_path, capsys):
    from marlrefine.cli import main

    cfg = small("gridworld")
    fresh_policy(cfg, tmp_path / "policy")
    args = ["sweep", "configs/gridworld.toml", "--seeds", "2", "--methods", "random,sobol", "--specs", "flame",
            "--budget", "4", "--policy", str(tmp_path / "policy"), "--out", str(tmp_path / "sw"), "--quiet"]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "| random | flame | 2 |" in out and "| sobol | flame | 2 |" in out
    assert main(args[:-1] + ["--workers", "0", "--quiet"]) == 2
    assert "parallel.workers must be in [1, 1,024], got 0" in capsys.readouterr().err


def test_an_unreachable_cluster_address_fails_fast_in_one_line():
    from marlrefine.parallel import ParallelError, _check_reachable

    with pytest.raises(ParallelError, match="no Ray cluster answers at 127.0.0.1:1"):
        _check_reachable("127.0.0.1:1", timeout=2.0)
    with pytest.raises(ParallelError, match="must be auto or HOST:PORT"):
        _check_reachable("nonsense")


def test_sweep_counts_the_rounds_its_certificates_kept():
    """sweep --refine with [loop] certificate_rollouts: per seed, how many rounds were kept."""
    from marlrefine.sweep import aggregate, markdown_table

    def run(seed, kept):
        return {"kind": "refine", "seed": seed, "specs": {}, "distance": 1.0, "return_kept": 1.0,
                "distance_normalised": None, "certified_any": {}, "corrected": {}, "corrected_all": {}, "steps": {},
                "clean": True, "refinement_rounds": len(kept), "cost": None, "inputs": "",
                **({"rounds_kept": kept} if kept else {})}

    agg = aggregate({"a": run(0, [True, False, True]), "b": run(1, [True]), "c": run(2, [])})
    assert agg["refine"]["rounds_kept_per_seed"] == [[True, False, True], [True], None]
    assert "refinement rounds whose policy was kept, per seed: 2 of 3, 1 of 1, –." in markdown_table(agg, {})


def test_cli_sweep_baselines_turns_them_on_in_every_run_and_needs_refine(tmp_path, capsys, monkeypatch):
    import marlrefine.sweep
    from marlrefine.cli import main

    seen = {}

    def fake_sweep(cfg, policy, out, seeds, methods, specs, refine, **kw):
        seen.update(baselines=cfg.refine.baselines, refine=refine)
        Path(out).mkdir(parents=True)
        (Path(out) / "sweep.md").write_text("table\n")
        return {"tasks": {"failed": 0}}

    monkeypatch.setattr(marlrefine.sweep, "run_sweep", fake_sweep)
    args = ["sweep", "configs/cacc.toml", "--seeds", "3", "--out", str(tmp_path / "sw"), "--quiet"]
    assert main(args + ["--baselines"]) == 2
    assert "--baselines adds the paper's baselines A and B to whole runs: pass --refine too" in capsys.readouterr().err
    assert not seen
    assert main(args + ["--refine", "--baselines"]) == 0
    assert seen == {"baselines": True, "refine": True}
    assert main(args[:-3] + ["--out", str(tmp_path / "sw2"), "--refine"]) == 0
    assert seen == {"baselines": False, "refine": True}  # the shipped config keeps them off
