"""The whole loop of one run (DESIGN "Data flow"): train or load π_old -> falsify
every spec -> Type-1 -> recheck -> Type-2 -> recheck -> classify -> baselines
A/B -> retest π_safe -> metrics -> report.

Every phase saves its output under the run directory (policies as
checkpoints, results in ``phases/<name>.json``); a re-run loads what is done
and continues with the phase that was in flight. Each phase's inputs are
recorded: a re-run with other inputs refuses or (``force``) recomputes what
they changed (:mod:`marlrefine.run_store`).
"""

from __future__ import annotations

import copy
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from marlrefine.config import Config, ConfigError
from marlrefine.experiment import (check_trained_on, falsify_policy, new_networks, policy_fingerprint, require_specs,
                                   train_policy)
from marlrefine.falsify.store import read_records
from marlrefine.metrics import corrected_pct, mean_return, policy_distance
from marlrefine.refine.classify import Replay, classify, corrected_by, replay
from marlrefine.refine.shaping import type1_reward
from marlrefine.refine.type1 import train_sub_policy, update_policy
from marlrefine.refine.type2 import find_saddle_states, safe_behaviour, train_type2
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.rollout import MixedStarts
from marlrefine.run_store import Run, counterexample_digest, phase_inputs
from marlrefine.rundir import DirectoryLock, prepare_dir, write_json


def _cex_arrays(cex: list[dict], names: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    params = np.array([[c["params"][n] for n in names] for c in cex], dtype=np.float64).reshape(-1, len(names))
    seeds = np.array([c["seed"] for c in cex], dtype=np.int64)
    return params, seeds


def _replay_dict(r: Replay) -> dict:
    return {"violated": r.violated.tolist(), "first_violation": r.first_violation.tolist(),
            "success": r.success.tolist(), "returns": r.returns.tolist()}


def _replay_from(d: dict) -> Replay:
    return Replay(np.array(d["violated"], bool), np.array(d["first_violation"], int), np.array(d["success"], bool),
                  np.array(d["returns"], float))


def require_counterexamples(run: Path) -> Path:
    """``run/counterexamples.json``, or a one-line error saying how to make it (refine without falsifying)."""
    path = Path(run) / "counterexamples.json"
    if not path.exists():
        raise ConfigError(f"'{run}' has no counterexamples.json; run `marlrefine falsify ... --out {run}` first")
    return path


def given_policy(run: Run):
    """π_old from ``[run] policy`` (None when the run trains its own)."""
    if not run.cfg.run.policy:
        return None
    check_trained_on(run.cfg, run.cfg.run.policy)
    policy, critic, _ = load_checkpoint(run.cfg.run.policy, expect=run.arch)
    return policy, critic, Path(run.cfg.run.policy)


def obtain_policy(run: Run, given=None):
    """π_old: ``given`` (loaded from ``[run] policy``) or trained into ``run/policies/old``."""
    if given is not None:
        return given
    target = run.path / "policies" / "old"
    if run.done("train") is None:
        t0 = time.perf_counter()
        train_policy(run.cfg, target, progress=run.progress)
        run.finish("train", {"seconds": time.perf_counter() - t0})
    policy, critic, _ = load_checkpoint(target, expect=run.arch)
    return policy, critic, target


def _trainer_start(run: Run, old, old_critic, seed: int):
    """Initial networks of π_sub and Policy A: fresh ones, or copies of π_old (``sub_init = "old"``)."""
    if run.cfg.refine.sub_init == "old":
        return copy.deepcopy(old), copy.deepcopy(old_critic)
    return new_networks(run.arch, seed)


def refine_counterexamples(run: Run, old, old_critic) -> dict:
    """Type-1, recheck, Type-2, recheck, classify and the baselines on ``run/counterexamples.json``."""
    cfg, rc = run.cfg, run.cfg.refine
    specs = cfg.build_specs()
    cex_path = run.path / "counterexamples.json"
    cex = json.loads(cex_path.read_text())
    names = run.cfg.make_env(1).param_space.names
    params, seeds = _cex_arrays(cex, names)
    n = len(cex)
    eval_env = cfg.make_env(max(1, min(64, n)))
    train_env = cfg.make_env(rc.num_envs, **({"horizon": rc.refine_horizon} if rc.refine_horizon else {}))
    seconds: dict[str, float] = {}

    def timed(name, fn):
        t0 = time.perf_counter()
        out = fn()
        seconds[name] = time.perf_counter() - t0
        return out

    # -- initial replay under π_old: who is irrecoverable ------------------- #
    initial = _replay_from(run.done("initial") or run.finish("initial", _replay_dict(
        replay(eval_env, old, specs, params, seeds))))
    rec = ~initial.irrecoverable & initial.violated
    p_rec, s_rec = params[rec], seeds[rec]

    # -- Type-1: π_sub (Alg. 1), then the ratio update of π_old (Alg. 2) ----- #
    if (t1 := run.done("type1")) is None:
        sub, sub_critic = _trainer_start(run, old, old_critic, rc.seed + 1)
        if len(p_rec):
            sub_cfg = rc.train_config(rc.sub_iterations, cfg.train)
            if rc.sub_check_every:
                sub_cfg = replace(sub_cfg, checkpoint_every=rc.sub_check_every)

            def sub_converged(policy) -> bool:
                return not replay(eval_env, policy, specs, p_rec, s_rec).violated.any()

            anchor1 = None
            if rc.update_ppo.anchor_coef > 0:  # π_old's own safe nominal behaviour
                anchor1 = safe_behaviour(cfg.make_env(min(256, rc.anchor_episodes)), old, specs, rc.anchor_episodes,
                                         rc.seed + 7)
            trainer = timed("type1_sub", lambda: train_sub_policy(
                train_env, sub, sub_critic, specs, p_rec, s_rec, sub_cfg, rc.shaping, run.progress,
                run.path / "logs" / "sub.csv", converged=sub_converged if rc.sub_check_every else None,
                jitter=rc.neighbourhood))
            sub_steps = trainer.env_steps
            updated, updated_critic, stats = timed("type1_update", lambda: update_policy(
                train_env, old, old_critic, sub, sub_critic, specs, p_rec, s_rec, rc.shaping, rc.update_ppo,
                rc.update_rounds, rc.update_rollouts, cfg.train.gamma, cfg.train.lam, rc.seed + 2, "sub",
                jitter=rc.neighbourhood, anchor=anchor1))
            update_steps, positive = stats.env_steps, stats.positive
        else:
            updated, updated_critic, sub_steps, update_steps, positive = old, old_critic, 0, 0, 0
        run.save_policy("sub", sub, sub_critic, steps=sub_steps)
        run.save_policy("updated", updated, updated_critic, steps=update_steps)
        after1 = replay(eval_env, updated, specs, params, seeds)
        t1 = run.finish("type1", {"steps_sub": sub_steps, "steps_update": update_steps, "positive_samples": positive,
                                  "sub_iterations": len(trainer.history) if len(p_rec) else 0,
                                  "seconds": dict(seconds), "after": _replay_dict(after1)})
    updated, updated_critic = run.load_policy("updated")
    after1 = _replay_from(t1["after"])

    # -- Type-2 from the saddle states of what is still failing (Alg. 3) ---- #
    if (t2 := run.done("type2")) is None:
        safe, safe_critic = updated, updated_critic
        if rc.type2_critic == "fresh":
            safe_critic = new_networks(run.arch, rc.seed + 6)[1]
        anchor = None
        saddles = None
        steps2, rounds, current = 0, [], after1
        t0 = time.perf_counter()
        for k in range(rc.type2_rounds):
            still = current.violated & rec
            if not still.any():
                break
            found = find_saddle_states(cfg.make_env, safe, specs, params[still], seeds[still])
            if not len(found):
                break
            # later rounds: the saddles that still fail make up about half of the starts
            saddles = found if saddles is None else saddles.merged(found.repeated(-(-len(saddles) // len(found))))
            if anchor is None and rc.type2_ppo.anchor_coef > 0:
                anchor = safe_behaviour(cfg.make_env(min(256, rc.anchor_episodes)), updated, specs,
                                        rc.anchor_episodes, rc.seed + 5, params[rec], seeds[rec])
            train_cfg = rc.train_config(rc.type2_iterations, cfg.train, rc.type2_ppo, rc.type2_epsilon)
            train_cfg = replace(train_cfg, seed=rc.seed + 10 * k, checkpoint_every=rc.type2_check_every)

            completed = ~after1.violated[rec] & after1.success[rec]

            def failures(policy):
                r = replay(eval_env, policy, specs, params[rec], seeds[rec])
                return int(r.violated.sum() + (completed & ~r.success).sum())

            safe, safe_critic, trainer = train_type2(
                train_env, safe, safe_critic, saddles, specs, train_cfg, rc.shaping, run.progress,
                run.path / "logs" / ("type2.csv" if k == 0 else f"type2_round{k + 1}.csv"),
                label=f"type-2 safe policy (round {k + 1})", anchor=anchor, failures=failures)
            steps2 += trainer.env_steps
            current = replay(eval_env, safe, specs, params, seeds)
            rounds.append({"saddles": int(len(found)), "still_failing": int((current.violated & rec).sum()),
                           "kept_iteration": trainer.best_iteration})
        seconds["type2"] = time.perf_counter() - t0
        run.save_policy("safe", safe, safe_critic, steps=steps2)
        after2 = replay(eval_env, safe, specs, params, seeds)
        t2 = run.finish("type2", {"steps": steps2, "rounds": rounds, "seconds": seconds["type2"],
                                  "saddle_times": [] if saddles is None else saddles.times.tolist(),
                                  "after": _replay_dict(after2)})
    after2 = _replay_from(t2["after"])

    # -- classify ------------------------------------------------------------ #
    classes = classify(initial, after2)
    fixed_by = corrected_by(after1, after2)
    for c, k, f, a1, a2 in zip(cex, classes, fixed_by, after1.violated, after2.violated):
        c["class"], c["corrected_by"] = str(k), f
        c["violated_after_type1"], c["violated_after_type2"] = bool(a1), bool(a2)
    write_json(cex_path, cex)

    # -- baselines (paper Fig. 5) --------------------------------------------- #
    baselines = run.done("baselines")
    if baselines is None and rc.baselines:
        res = {}
        a_iters = rc.baseline_a_iterations or cfg.train.iterations
        pol_a, crit_a = _trainer_start(run, old, old_critic, rc.seed + 3)  # Policy A starts where π_sub does
        t0 = time.perf_counter()
        steps_a = 0
        if len(p_rec):
            tr = MAPPOTrainer(train_env, pol_a, crit_a, rc.train_config(a_iters, cfg.train),
                              MixedStarts(p_rec, s_rec, 0.5), specs, type1_reward(rc.shaping, use_beta=False))
            tr.train(run.path / "logs" / "baseline_a.csv", progress=run.progress, label="baseline A (penalty without β)")
            steps_a = tr.env_steps
        run.save_policy("A", pol_a, crit_a, steps=steps_a)
        res["A"] = {"steps": steps_a, "seconds": time.perf_counter() - t0,
                    "after": _replay_dict(replay(eval_env, pol_a, specs, params, seeds))}
        t0 = time.perf_counter()
        sub, sub_critic = run.load_policy("sub")
        if len(p_rec):
            pol_b, crit_b, stats_b = update_policy(train_env, old, old_critic, sub, sub_critic, specs, p_rec, s_rec,
                                                   rc.shaping, rc.update_ppo, rc.update_rounds, rc.update_rollouts,
                                                   cfg.train.gamma, cfg.train.lam, rc.seed + 2, "one",
                                                   jitter=rc.neighbourhood)
            steps_b = t1["steps_sub"] + stats_b.env_steps
        else:
            pol_b, crit_b, steps_b = old, old_critic, 0
        run.save_policy("B", pol_b, crit_b, steps=steps_b)
        res["B"] = {"steps": steps_b, "seconds": time.perf_counter() - t0 + t1["seconds"].get("type1_sub", 0.0),
                    "after": _replay_dict(replay(eval_env, pol_b, specs, params, seeds))}
        res["C"] = {"steps": t1["steps_sub"] + t1["steps_update"] + t2["steps"],
                    "seconds": sum(t1["seconds"].values()) + t2["seconds"], "after": t2["after"]}
        baselines = run.finish("baselines", res)
    out = {"n": n, "recoverable": int(rec.sum()), "classes": classes.tolist(), "baselines": {}}
    for key, b in (baselines or {}).items():
        out["baselines"][key] = {"corrected_pct": corrected_pct(np.array(b["after"]["violated"], bool), rec),
                                 "steps": int(b["steps"]), "seconds": float(b["seconds"])}
    return out


def run_pipeline(cfg: Config, path: str | Path, progress: bool = True, falsify: bool = True,
                 force: bool = False) -> dict:
    """The whole loop; returns the metrics (also written to ``metrics.json``) and writes the report.

    ``falsify=False`` refines the counterexamples already in ``path/counterexamples.json``.
    A directory holding results of other inputs is refused, or with ``force`` recomputed from the
    first phase they changed (:meth:`Run.reconcile`). One process at a time writes a run directory.
    """
    require_specs(cfg)
    with DirectoryLock(prepare_dir(path)):
        return _run_locked(Run(path, cfg, progress), falsify, force)


def _run_locked(run: Run, falsify: bool, force: bool) -> dict:
    cfg, progress = run.cfg, run.progress
    given = given_policy(run)
    identity = policy_fingerprint(given[0]) if given else None
    cex_given = None
    if not falsify:
        cex_given = counterexample_digest(json.loads(require_counterexamples(run.path).read_text()))
    run.reconcile(phase_inputs(cfg, identity, cex_given), force, given=not falsify)
    (run.path / "phases").mkdir(exist_ok=True)
    (run.path / "logs").mkdir(exist_ok=True)
    (run.path / "config.toml").write_text(cfg.to_toml())
    seconds: dict[str, float] = {}
    old, old_critic, old_dir = obtain_policy(run, given)
    seconds["train"] = (run.done("train") or {}).get("seconds", 0.0)
    t0 = time.perf_counter()
    if run.done("falsify") is None:
        if falsify:
            falsify_policy(cfg, old, run.path, progress=progress)
        run.finish("falsify", {"seconds": time.perf_counter() - t0, "given": not falsify})
    seconds["falsify"] = run.done("falsify")["seconds"]
    refined = refine_counterexamples(run, old, old_critic)
    t1, t2 = run.done("type1"), run.done("type2")
    seconds.update({"type1_sub": t1["seconds"].get("type1_sub", 0.0), "type1_update": t1["seconds"].get("type1_update", 0.0),
                    "type2": t2["seconds"]})
    safe, _ = run.load_policy("safe")

    if cfg.refine.retest and run.done("retest") is None:
        t0 = time.perf_counter()
        retest_cfg = replace(cfg, falsify=replace(cfg.falsify, seed=cfg.falsify.seed + 1))
        falsify_policy(retest_cfg, safe, run.path / "retest", progress=progress)
        run.finish("retest", {"seconds": time.perf_counter() - t0})
    seconds["retest"] = (run.done("retest") or {}).get("seconds", 0.0)

    if (m := run.done("measure")) is None:
        t0 = time.perf_counter()
        env = cfg.make_env(min(cfg.refine.num_envs * 4, 256))
        rng = np.random.default_rng(cfg.refine.seed + 4)
        nominal = env.param_space.sample(cfg.refine.distance_episodes, rng)
        nominal_seeds = rng.integers(0, 2**31 - 1, size=len(nominal))
        cex = json.loads((run.path / "counterexamples.json").read_text())
        cp, cs = _cex_arrays(cex, env.param_space.names)
        dist = policy_distance(env, old, safe, np.concatenate([nominal, cp]), np.concatenate([nominal_seeds, cs]))
        r_old = mean_return(env, old, nominal, nominal_seeds)
        r_new = mean_return(env, safe, nominal, nominal_seeds)
        m = run.finish("measure", {"distance": {"mean": dist.mean, "std": dist.std, "n": dist.n},
                                   "return_old": r_old, "return_new": r_new,
                                   "seconds": time.perf_counter() - t0})
    seconds["measure"] = m["seconds"]
    if (rp := run.done("replays")) is None:
        t0 = time.perf_counter()
        rp = run.finish("replays", {"replays": write_replays(run, old, safe), "seconds": time.perf_counter() - t0})
    seconds["replays"] = rp["seconds"]
    metrics = build_metrics(run, refined, m, seconds, old_dir)
    metrics["replays"] = rp["replays"]
    write_json(run.path / "metrics.json", metrics)
    from marlrefine.report.markdown import write_report
    write_report(run.path)
    return metrics


def write_replays(run: Run, old, safe) -> list[dict]:
    """One GIF per spec: a counterexample under π_old (left) and π_safe (right), paper Fig. 3 e-h."""
    from marlrefine.envs import make_env
    from marlrefine.report.replays import can_render, episode_frames, pick_counterexample, side_by_side, write_gif

    cfg = run.cfg
    probe = cfg.make_env(1)
    if cfg.run.replay_every < 1 or not can_render(probe):
        return []
    env = make_env(cfg.env.id, 1, **{**cfg.env.options, "render_mode": "rgb_array"})
    cex = json.loads((run.path / "counterexamples.json").read_text())
    out = []
    for spec in cfg.build_specs():
        c = pick_counterexample(cex, spec.name)
        if c is None:
            continue
        (params,), (seed,) = _cex_arrays([c], probe.param_space.names)
        frames = side_by_side(episode_frames(env, old, params, seed, cfg.run.replay_every),
                              episode_frames(env, safe, params, seed, cfg.run.replay_every))
        rel = Path("figures") / f"replay_{spec.name}.gif"
        write_gif(run.path / rel, frames)
        out.append({"spec": spec.name, "path": rel.as_posix(), "class": c.get("class"), "params": c["params"],
                    "seed": int(seed), "frames": len(frames)})
    return out


def build_metrics(run: Run, refined: dict, measured: dict, seconds: dict, old_dir: Path) -> dict:
    """``metrics.json`` in the schema of DESIGN.md (plus a few extra keys)."""
    cfg = run.cfg
    cex = json.loads((run.path / "counterexamples.json").read_text())
    specs = {}
    for spec in cfg.build_specs():
        mine = [c for c in cex if c["spec"] == spec.name]
        store = run.path / "falsify" / f"{spec.name}.jsonl"
        found = sum(r["violated"] for r in read_records(store)) if store.exists() else 0
        retest = run.path / "retest" / "falsify" / f"{spec.name}.jsonl"
        rt = read_records(retest) if retest.exists() else []
        specs[spec.name] = {
            "found": found, "distinct": len(mine),
            "after_type1": sum(c["violated_after_type1"] for c in mine),
            "after_type2": sum(c["violated_after_type2"] for c in mine),
            "irrecoverable": sum(c["class"] == "irrecoverable" for c in mine),
            "retest_found": sum(r["violated"] for r in rt),
            "retest_recoverable": sum(r["violated"] and r["violation_step"] > 0 for r in rt),
            "retest_evaluations": len(rt),
        }
    t1, t2 = run.done("type1"), run.done("type2")
    r_old, r_new = measured["return_old"], measured["return_new"]
    return {
        "env": cfg.env.id, "policy": str(old_dir), "specs": specs, "distance": measured["distance"],
        "return_kept": (r_new / r_old) if r_old != 0 else None, "return_old": r_old, "return_new": r_new,
        "steps": {"sub": t1["steps_sub"], "update": t1["steps_update"], "type2": t2["steps"]},
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "baselines": refined["baselines"],
        "classes": {k: refined["classes"].count(k) for k in ("type1", "type2", "irrecoverable", "uncorrected")},
    }
