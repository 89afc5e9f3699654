"""One pass of the loop (paper §4): train or load π_old -> falsify every spec -> Type-1 ->
recheck -> Type-2 -> recheck -> classify -> baselines A/B -> retest π_safe -> metrics -> report.

The phases themselves are in :mod:`marlrefine.phases`; this module runs them in order on a
run directory (:mod:`marlrefine.run_store`): a finished phase is read back, the one in flight
is recomputed, and a re-run with other inputs refuses or (``force``) recomputes what they
changed. ``docs/ARCHITECTURE.md`` has the data flow.
"""

from __future__ import annotations

import json
import time
from pathlib import Path


from marlrefine.builders import specs_from
from marlrefine.config import Config, ConfigError
from marlrefine.experiment import check_trained_on, require_specs, train_policy
from marlrefine.falsify.store import read_records
from marlrefine.loop import run_loop
from marlrefine.metrics import corrected_pct, corrected_pct_all
from marlrefine.phases import (Baselines, RunContext, SeedStreams, baselines_phase, classify_phase, falsify_phase,
                               certify_phase, measure_phase, replays_phase, resumable, retest_phase, type1_phase,
                               type2_phase)
from marlrefine.records import (Counterexample, Measurement, Replay, RunMetrics, SpecCounts, Type1Result,
                                Type2Result, read_counterexamples)
from marlrefine.rl.checkpoint import load_checkpoint, policy_fingerprint
from marlrefine.run_store import Run, counterexample_digest, phase_inputs
from marlrefine.rundir import DirectoryLock, prepare_dir, write_json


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


def refine_counterexamples(run: Run, old, old_critic, seeds: SeedStreams | None = None, campaign=None) -> dict:
    """Type-1, recheck, Type-2, recheck, classify and the baselines on ``run/counterexamples.json``
    (one refinement round; ``seeds``: its seed streams, default round 0's; ``campaign``: the
    directory of the campaign on ``old``, default ``run``'s own)."""
    ctx = RunContext(run, read_counterexamples(run.path / "counterexamples.json"), seeds, campaign)
    initial = resumable(run, "initial", Replay, lambda: ctx.recheck(old))
    rec = ~initial.irrecoverable & initial.violated
    type1 = resumable(run, "type1", Type1Result, lambda: type1_phase(ctx, old, old_critic, rec))
    updated, updated_critic = run.load_policy("updated")
    type2 = resumable(run, "type2", Type2Result, lambda: type2_phase(ctx, updated, updated_critic, type1.after, rec))
    classes = [c.cls for c in classify_phase(ctx, initial, type1.after, type2.after)]
    baselines = None
    if run.cfg.refine.baselines or run.done("baselines") is not None:
        baselines = resumable(run, "baselines", Baselines,
                              lambda: baselines_phase(ctx, old, old_critic, rec, type1, type2))
    out = {"n": len(ctx.counterexamples), "recoverable": int(rec.sum()), "classes": classes, "baselines": {}}
    for key, b in (baselines.results if baselines else {}).items():
        out["baselines"][key] = {"corrected_pct": corrected_pct(b.after.violated, rec),
                                 "corrected_pct_all": corrected_pct_all(b.after.violated), "steps": int(b.steps),
                                 "seconds": float(b.seconds), **b.details}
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
    if run.done("falsify") is None:
        spent = falsify_phase(cfg, old, run.path, progress) if falsify else 0.0
        run.finish("falsify", {"seconds": spent, "given": not falsify})
    seconds["falsify"] = run.done("falsify")["seconds"]
    refined = refine_counterexamples(run, old, old_critic)
    t1, t2 = Type1Result.from_json(run.done("type1")), Type2Result.from_json(run.done("type2"))
    seconds.update({"type1_sub": t1.seconds.get("type1_sub", 0.0), "type1_update": t1.seconds.get("type1_update", 0.0),
                    "type2": t2.seconds})
    safe, _ = run.load_policy("safe")

    if cfg.refine.retest and run.done("retest") is None:
        run.finish("retest", {"seconds": retest_phase(cfg, safe, run.path / "retest", progress)})
    seconds["retest"] = (run.done("retest") or {}).get("seconds", 0.0)

    counterexamples = read_counterexamples(run.path / "counterexamples.json")
    measured = resumable(run, "measure", Measurement, lambda: measure_phase(cfg, old, safe, counterexamples,
                                                                          SeedStreams(cfg.refine.seed)))
    seconds["measure"] = measured.seconds
    if (loop := run.done("loop")) is None:
        t0 = time.perf_counter()
        loop = run_loop(run, old, refine_counterexamples)
        loop["seconds"] = time.perf_counter() - t0
        run.finish("loop", loop)
    seconds["loop"] = loop["seconds"]
    final, _, _ = load_checkpoint(run.path / loop["final"], expect=run.arch)
    if (rp := run.done("replays")) is None:
        t0 = time.perf_counter()
        unresolved = [Counterexample.from_json(c) for c in loop.get("unresolved", [])]
        rp = run.finish("replays", {"replays": replays_phase(cfg, run.path, old, final, counterexamples, unresolved),
                                    "seconds": time.perf_counter() - t0})
    seconds["replays"] = rp["seconds"]
    certificate = None
    if cfg.certify.enabled:
        if (cp := run.done("certify")) is None:
            t0 = time.perf_counter()
            rows = {r["round"]: r for r in loop.get("rounds", [])}
            campaign = run.path / (rows[loop["final_round"]]["campaign"] if loop.get("final_round") in rows else "retest")
            cp = run.finish("certify", {**certify_phase(cfg, run.path, old, final, campaign, progress),
                                        "seconds": time.perf_counter() - t0})
        seconds["certify"] = cp["seconds"]
        certificate = {k: v for k, v in cp.items() if k != "seconds"}
    metrics = build_metrics(run, counterexamples, refined, measured, seconds, old_dir, t1, t2)
    metrics.replays = rp["replays"]
    metrics.loop = {k: v for k, v in loop.items() if k != "seconds"}
    metrics.certificate = certificate
    write_json(run.path / "metrics.json", metrics.to_json())
    from marlrefine.report.markdown import write_report
    write_report(run.path)
    return metrics.to_json()


def build_metrics(run: Run, counterexamples: list[Counterexample], refined: dict, measured: Measurement,
                  seconds: dict, old_dir: Path, t1: Type1Result, t2: Type2Result) -> RunMetrics:
    """``metrics.json``: per spec the counts before and after refinement and in the retest, D_v,
    the return kept, steps, seconds, the baselines and the classes."""
    specs = {}
    for spec in specs_from(run.cfg):
        mine = [c for c in counterexamples if c.spec == spec.name]
        store = run.path / "falsify" / f"{spec.name}.jsonl"
        found = sum(r["violated"] for r in read_records(store)) if store.exists() else 0
        retest = run.path / "retest" / "falsify" / f"{spec.name}.jsonl"
        rt = read_records(retest) if retest.exists() else []
        specs[spec.name] = SpecCounts(
            found=found, distinct=len(mine), after_type1=sum(c.violated_after_type1 for c in mine),
            after_type2=sum(c.violated_after_type2 for c in mine),
            irrecoverable=sum(c.cls == "irrecoverable" for c in mine), retest_found=sum(r["violated"] for r in rt),
            retest_recoverable=sum(r["violated"] and r["violation_step"] > 0 for r in rt), retest_evaluations=len(rt))
    r_old, r_new = measured.return_old, measured.return_new
    return RunMetrics(
        env=run.cfg.env.id, policy=str(old_dir), specs=specs, distance=measured.distance,
        return_kept=(r_new / r_old) if r_old != 0 else None, return_old=r_old, return_new=r_new,
        steps={"sub": t1.steps_sub, "update": t1.steps_update, "type2": t2.steps},
        seconds={k: round(v, 3) for k, v in seconds.items()}, baselines=refined["baselines"],
        classes={k: refined["classes"].count(k) for k in ("type1", "type2", "irrecoverable", "uncorrected")})
