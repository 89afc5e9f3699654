"""A whole run (paper §4): π_old (trained or given) -> falsify every spec -> the loop of refinement
rounds (round 0 first) -> replays -> certificate -> ``metrics.json`` and ``report.md``.

The phases are declared in :data:`marlrefine.phases.PHASES` and run through one resumable runner
(:func:`marlrefine.phases.run_phase`) on a run directory (:mod:`marlrefine.run_store`): a finished
phase is read back, the one in flight is recomputed, and a re-run with other inputs refuses or
(``force``) recomputes what they changed. ``docs/ARCHITECTURE.md`` has the data flow.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from marlrefine.builders import specs_from
from marlrefine.config import Config, ConfigError
from marlrefine.cost import run_cost
from marlrefine.experiment import check_trained_on, require_specs
from marlrefine.falsify.store import store_counts
from marlrefine.metrics import corrected_pct, corrected_pct_all, return_kept
from marlrefine.numerics import numerics_report
from marlrefine.phases import CERTIFY, FALSIFY, LOOP, PHASES, REPLAYS, TRAIN, RoundContext, refine_round, run_phase
from marlrefine.records import PolicyFigures, RunMetrics, SpecCounts, read_counterexamples
from marlrefine.rl.checkpoint import load_checkpoint, policy_fingerprint
from marlrefine.run_store import RunDir, counterexample_digest, phase_inputs
from marlrefine.rundir import DirectoryLock, prepare_dir, read_json, write_json


def require_counterexamples(run: Path) -> Path:
    """``run/counterexamples.json``, or a one-line error saying how to make it (refine without falsifying)."""
    path = Path(run) / "counterexamples.json"
    if not path.exists():
        raise ConfigError(f"'{run}' has no counterexamples.json; run `marlrefine falsify ... --out {run}` first")
    return path


def run_pipeline(cfg: Config, path: str | Path, progress: bool = True, falsify: bool = True,
                 force: bool = False) -> dict[str, Any]:
    """The whole loop; returns the metrics (also written to ``metrics.json``) and writes the report.

    ``falsify=False`` refines the counterexamples already in ``path/counterexamples.json``.
    A directory holding results of other inputs is refused, or with ``force`` recomputed from the
    first phase they changed (:meth:`RunDir.reconcile`). One process at a time writes a run directory.
    """
    require_specs(cfg)
    with DirectoryLock(prepare_dir(path)):
        given = not falsify and not falsified_here(Path(path))
        return _run_locked(RunDir(path, cfg, progress, counterexamples_given=given), force)


def falsified_here(run: Path) -> bool:
    """Whether ``run/counterexamples.json`` is the one the run's own falsify phase wrote, unchanged
    (``refine --run`` on a finished ``run`` then continues it instead of refining a given file)."""
    record = run / "phases" / "falsify.json"
    if not record.exists() or not (run / "counterexamples.json").exists():
        return False
    done = read_json(record, "delete it to recompute phase 'falsify', or rerun with --force")
    if not isinstance(done, dict) or done.get("given", True) or "counterexamples" not in done:
        return False
    return bool(done["counterexamples"] == counterexample_digest(run / "counterexamples.json"))


def _run_locked(run: RunDir, force: bool) -> dict[str, Any]:
    cfg = run.cfg
    given = None
    if cfg.run.policy:
        check_trained_on(cfg, cfg.run.policy)
        given = load_checkpoint(cfg.run.policy, expect=run.arch)[:2]
    cex_given = None
    if run.counterexamples_given:
        cex_given = counterexample_digest(require_counterexamples(run.path))
    run.reconcile(PHASES, phase_inputs(cfg, PHASES, policy_fingerprint(given[0]) if given else None, cex_given), force)
    (run.path / "config.toml").write_text(cfg.to_toml())
    ctx = RoundContext(run, 0, [], {"old": given} if given else {})
    run_phase(ctx, TRAIN)  # π_old, unless [run] policy gave it
    ctx.policies["start"] = ctx.old
    run_phase(ctx, FALSIFY)
    ctx.set_counterexamples(read_counterexamples(run.path / "counterexamples.json"))
    refine_round(ctx)  # round 0: π_old -> π_1 on the counterexamples of the first campaign
    run_phase(ctx, LOOP)  # round 1's campaign on π_1, then rounds 1.. (rounds/<k>/), π_final
    run_phase(ctx, REPLAYS)
    run_phase(ctx, CERTIFY)
    metrics = build_metrics(ctx, Path(cfg.run.policy) if given else run.path / "policies" / "old")
    run.refresh_policy_meta()
    write_json(run.path / "metrics.json", metrics.to_json())
    from marlrefine.report.markdown import write_report
    write_report(run.path)
    return metrics.to_json()


def build_metrics(ctx: RoundContext, old_dir: Path) -> RunMetrics:
    """``metrics.json``: per spec the counts before and after refinement (round 0) and in the
    retest, D_v, the return kept, steps, seconds, the baselines, the classes and the certificate."""
    run, r = ctx.run, ctx.records
    counterexamples = r["classify"].applied(ctx.counterexamples)
    specs = {}
    for spec in specs_from(run.cfg):
        mine = [c for c in counterexamples if c.spec == spec.name]
        found = store_counts(run.path / "falsify" / f"{spec.name}.jsonl")
        retest = store_counts(run.path / "retest" / "falsify" / f"{spec.name}.jsonl")
        specs[spec.name] = SpecCounts(
            found=found.violated, distinct=len(mine), after_type1=sum(c.violated_after_type1 for c in mine),
            after_type2=sum(c.violated_after_type2 for c in mine),
            irrecoverable=sum(c.cls == "irrecoverable" for c in mine), retest_found=retest.violated,
            retest_recoverable=retest.recoverable, retest_evaluations=retest.evaluations, bo_fallbacks=found.fallbacks)
    t1, t2, measured = r["type1"], r["type2"], r["measure"]
    seconds = {"train": r["train"]["seconds"] if "train" in r else 0.0, "falsify": r["falsify"]["seconds"],
               "type1_sub": t1.seconds.get("type1_sub", 0.0), "type1_update": t1.seconds.get("type1_update", 0.0),
               "type2": t2.seconds, "retest": (run.done("retest") or {}).get("seconds", 0.0),
               "measure": measured.seconds, "loop": r["loop"]["seconds"], "replays": r["replays"]["seconds"]}
    if "certify" in r:
        seconds["certify"] = r["certify"]["seconds"]
    recoverable = r["initial"].recoverable
    r_old, r_new = measured.return_old, measured.return_new
    first_pass = PolicyFigures("policies/safe", 1, measured.distance, return_kept(r_old, r_new), r_old,
                               r_new, r["classify"].count())
    baselines = {}
    for key, b in (r["baselines"].results if "baselines" in r else {}).items():
        baselines[key] = {"corrected_pct": corrected_pct(b.after.violated, recoverable),
                          "corrected_pct_all": corrected_pct_all(b.after.violated), "steps": int(b.steps),
                          "seconds": float(b.seconds), **b.details}
    return RunMetrics(
        env=run.cfg.env.id, policy=str(old_dir), final=final_figures(r["loop"], first_pass), first_pass=first_pass,
        specs=specs, steps={"sub": t1.steps_sub, "update": t1.steps_update, "type2": t2.steps},
        seconds={k: round(v, 3) for k, v in seconds.items()}, baselines=baselines, replays=r["replays"]["replays"],
        loop={k: v for k, v in r["loop"].items() if k != "seconds"},
        certificate={k: v for k, v in r["certify"].items() if k != "seconds"} if "certify" in r else None,
        cost=run_cost(run.path, [s.name for s in run.cfg.specs], r["loop"], seconds), numerics=numerics_report())


def final_figures(loop: Mapping[str, Any], first_pass: PolicyFigures) -> PolicyFigures:
    """π_final's figures: π_k is round 0's π_safe for k = 1, else the policy that the loop's row
    k-1 refined (its D_v, return kept and classes)."""
    k = loop.get("final_round") or 1
    if k == 1:
        return replace(first_pass, policy=loop.get("final", "policies/final"))
    row = next(row for row in loop["rounds"] if row["round"] == k - 1)
    return PolicyFigures(loop["final"], k, row["distance"], row["return_kept"], first_pass.return_old,
                         row.get("return_new"), row.get("classes"))
