"""``marlrefine sweep``: many falsification campaigns (or whole refinement runs) over seeds,
methods and specs, each a task with its own run directory, then one aggregate.

Layout under ``--out``::

    sweep.json, sweep.md, sweep.png          the aggregate (rewritten at the end)
    falsify/<method>/<spec>/seed<k>/         one campaign: falsify/<spec>.jsonl, result.json
    refine/seed<k>/                          one ``marlrefine run`` (with --refine): metrics.json, ...

A task whose ``result.json`` exists, made from the same inputs (config, policy weights, task),
is skipped, so a sweep that was interrupted and is run again only runs what did not finish; a
finished task of other inputs is refused, or recomputed with ``force``. A task that was cut off mid-way resumes from its own
store (complete batches) or its finished phases, so the files end up the same as those of an
uninterrupted sweep. Tasks receive the config as a plain dict and paths; on a cluster the policy
and ``--out`` must be on a filesystem that every node sees.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import statistics
from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import Any

from marlrefine.builders import spec_from
from marlrefine.config import Config, ConfigError, LoopConfig, ParallelConfig, parse_config
from marlrefine.errors import RunDirError
from marlrefine.falsify.base import METHODS
from marlrefine.rundir import DirectoryLock, digest, prepare_dir, write_json


def _task_config(config: dict, **falsify) -> Config:
    cfg = parse_config(config, "<sweep task>")
    return replace(cfg, falsify=replace(cfg.falsify, **falsify), parallel=ParallelConfig())


def campaign_task(config: dict, policy: str, method: str, spec: str, seed: int, out: str, inputs: str = "") -> dict:
    """One falsification campaign in this process; its summary (also ``out/result.json``)."""
    import torch

    from marlrefine.experiment import load_policy
    from marlrefine.falsification import falsify_policy
    from marlrefine.falsify.campaign import distinct_counterexamples

    torch.set_num_threads(1)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "worker.pid").write_text(str(os.getpid()))  # which process ran it last
    cfg = _task_config(config, method=method, seed=int(seed))
    pol = load_policy(policy)[0]
    res = falsify_policy(cfg, pol, out_dir, [spec], progress=False, plots=False)[spec]
    space = cfg.probe_env.param_space
    summary = {"kind": "falsify", "method": method, "spec": spec, "seed": int(seed), "evaluations": res.evaluations,
               "violations": len(res.violations),
               "distinct": len(distinct_counterexamples(res.records, space, cfg.falsify.exclusion_radius)),
               "first_counterexample": res.first_counterexample,
               "lowest_robustness": res.lowest_robustness if res.records else None,
               "inputs": inputs}
    write_json(out_dir / "result.json", summary)
    return summary


def refine_task(config: dict, policy: str, seed: int, out: str, inputs: str = "", force: bool = False) -> dict:
    """One whole ``marlrefine run`` (falsify -> Type-1 -> Type-2 -> baselines -> retest) for one seed."""
    import torch

    from marlrefine.pipeline import run_pipeline

    torch.set_num_threads(1)
    out_dir = Path(out)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "worker.pid").write_text(str(os.getpid()))
    cfg = _task_config(config, seed=int(seed))
    cfg = replace(cfg, refine=replace(cfg.refine, seed=int(seed)), run=replace(cfg.run, policy=policy))
    m = run_pipeline(cfg, out_dir, progress=False, force=force)
    loop = m.get("loop") or {}
    final = m["final"]
    any_final = (final.get("certificate") or {}).get("any") or {}
    any_old = ((m.get("certificate") or {}).get("old") or {}).get("any") or {}
    summary = {"kind": "refine", "seed": int(seed), "specs": m["first_pass"]["specs"],
               "distance": final["distance"]["mean"], "return_kept": final["return_kept"],
               "distance_normalised": (final["distance"].get("normalised") or {}).get("mean"),
               "certified_any": {"old": any_old.get("p"), "final": any_final.get("p"),
                                 "separate": bool(any_old and any_final and any_final["high"] < any_old["low"])},
               "corrected": {k: v["corrected_pct"] for k, v in m.get("baselines", {}).items()},
               "corrected_all": {k: v.get("corrected_pct_all") for k, v in m.get("baselines", {}).items()},
               "steps": {k: v["steps"] for k, v in m.get("baselines", {}).items()},
               "clean": loop.get("clean"), "refinement_rounds": loop.get("refinement_rounds"),
               "cost": (m.get("cost") or {}).get("total"), "inputs": inputs,
               # [loop] certificate_rollouts: per refinement round, whether its policy was kept
               **({"rounds_kept": [bool(c["kept"]) for c in loop["certificates"]]} if loop.get("certificates") else {})}
    write_json(out_dir / "result.json", summary)
    return summary


def plan_tasks(cfg: Config, policy: str, seeds: int, methods: Sequence[str], specs: Sequence[str], refine: bool,
               out: Path, policy_identity: str = "", force: bool = False) -> tuple[list[tuple[str, dict]], dict[str, dict]]:
    """The (key, kwargs) tasks still to run and the results of those already finished.

    A finished task whose recorded inputs differ (config without [parallel], policy weights, task)
    is refused, or with ``force`` deleted and planned again.
    """
    config = cfg.to_dict()
    stable = {k: v for k, v in config.items() if k != "parallel"}
    # options added later, at their defaults, leave the inputs of sweeps made before them unchanged
    if stable.get("loop") == dataclasses.asdict(LoopConfig()):
        del stable["loop"]
    if stable["falsify"].get("acquisition") == "qlogei":
        stable["falsify"] = {k: v for k, v in stable["falsify"].items() if k != "acquisition"}
    todo, finished = [], {}
    planned: list[tuple[str, Callable[..., dict[str, Any]], dict[str, Any]]]
    if refine:
        planned = [(f"refine/seed{k}", refine_task, {"seed": k}) for k in range(seeds)]
    else:
        planned = [(f"falsify/{m}/{s}/seed{k}", campaign_task, {"method": m, "spec": s, "seed": k})
                   for m in methods for s in specs for k in range(seeds)]
    for key, _fn, kw in planned:
        result = out / key / "result.json"
        inputs = digest({"config": stable, "policy": policy_identity, "task": kw})
        if result.exists():
            done = json.loads(result.read_text())
            if done.get("inputs") == inputs:
                finished[key] = done
                continue
            if not force:
                raise RunDirError(f"sweep task '{out / key}' finished with other inputs (config, specs or policy "
                                  f"changed); rerun with --force to recompute such tasks, or use another --out")
            shutil.rmtree(out / key)
        todo.append((key, {"config": config, "policy": policy, "out": str(out / key), "inputs": inputs,
                           **({"force": force} if refine else {}), **kw}))
    return todo, finished


def _stats(values: Sequence[float]) -> dict:
    v = [float(x) for x in values]
    if not v:
        return {"mean": None, "std": None, "median": None, "n": 0}
    return {"mean": statistics.fmean(v), "std": statistics.pstdev(v) if len(v) > 1 else 0.0,
            "median": statistics.median(v), "n": len(v)}


def aggregate(results: dict[str, dict]) -> dict:
    """Per method and spec (falsification) or per spec (refinement): mean ± std and median over seeds."""
    out: dict = {"falsify": {}, "refine": {}}
    groups: dict[tuple[str, str], list[dict]] = {}
    runs = []
    for r in results.values():
        if r.get("kind") == "falsify":
            groups.setdefault((r["method"], r["spec"]), []).append(r)
        elif r.get("kind") == "refine":
            runs.append(r)
    for (method, spec), rows in sorted(groups.items()):
        firsts = [r["first_counterexample"] for r in rows if r["first_counterexample"] is not None]
        out["falsify"].setdefault(method, {})[spec] = {
            "seeds": len(rows), "distinct": _stats([r["distinct"] for r in rows]),
            "distinct_per_seed": [r["distinct"] for r in sorted(rows, key=lambda r: r["seed"])],
            "falsification_rate": sum(r["violations"] > 0 for r in rows) / len(rows),
            "evaluations_to_first": _stats(firsts),
            "lowest_robustness": _stats([r["lowest_robustness"] for r in rows if r["lowest_robustness"] is not None]),
        }
    if runs:
        specs = sorted({s for r in runs for s in r["specs"]})
        out["refine"] = {
            "seeds": len(runs),
            "specs": {s: {col: _stats([r["specs"][s][col] for r in runs if s in r["specs"]])
                          for col in ("found", "after_type1", "after_type2", "irrecoverable", "retest_found")}
                      for s in specs},
            "distance": _stats([r["distance"] for r in runs]),
            "return_kept": _stats([r["return_kept"] for r in runs]),
            "distance_normalised": _stats([r["distance_normalised"] for r in runs
                                           if r.get("distance_normalised") is not None]),
            **{field: {k: _stats([r[field][k] for r in runs if r.get(field, {}).get(k) is not None])
                       for k in sorted({k for r in runs for k in r.get(field, {})})}
               for field in ("corrected", "corrected_all", "steps")},
            # the loop: refinement rounds of the runs that came back clean, and how many did
            "rounds_to_clean": _stats([r["refinement_rounds"] for r in runs if r.get("clean")]),
            "clean": sum(bool(r.get("clean")) for r in runs),
            "refinement_rounds_per_seed": [r.get("refinement_rounds") for r in sorted(runs, key=lambda r: r["seed"])],
            "clean_per_seed": [r.get("clean") for r in sorted(runs, key=lambda r: r["seed"])],
            "rounds_kept_per_seed": [r.get("rounds_kept") for r in sorted(runs, key=lambda r: r["seed"])],
            # π_final's certified P(any spec fails), and in how many seeds its interval lies below π_old's
            "certified_any_final": _stats([r["certified_any"]["final"] for r in runs
                                           if (r.get("certified_any") or {}).get("final") is not None]),
            "certified_separate": sum(bool((r.get("certified_any") or {}).get("separate")) for r in runs),
            # where the time went: each run's total seconds and counted env steps, and the
            # refinement's env steps (π_sub + Alg. 2 + Type-2) per round
            "cost_seconds": _stats([r["cost"]["seconds"] for r in runs if r.get("cost")]),
            "cost_env_steps": _stats([r["cost"]["env_steps"] for r in runs if r.get("cost")]),
            "refinement_env_steps_per_round": _stats([s for r in runs if r.get("cost")
                                                      for s in r["cost"]["refinement_env_steps"]]),
        }
    return out


def _pm(s: dict, digits: int = 1) -> str:
    if not s or s["n"] == 0:
        return "–"
    return f"{s['mean']:.{digits}f} ± {s['std']:.{digits}f} (median {s['median']:.{digits}f})"


def markdown_table(agg: dict, failures: dict[str, str]) -> str:
    lines = []
    if agg["falsify"]:
        lines += ["| method | spec | seeds | distinct counterexamples | falsification rate | evaluations to first |",
                  "|---|---|---|---|---|---|"]
        for method, by_spec in agg["falsify"].items():
            for spec, a in by_spec.items():
                lines.append(f"| {method} | {spec} | {a['seeds']} | {_pm(a['distinct'])} | "
                             f"{a['falsification_rate']:.0%} | {_pm(a['evaluations_to_first'])} |")
    if agg["refine"]:
        r = agg["refine"]
        lines += ["", f"Refinement over {r['seeds']} seeds (mean ± std); the table is the first pass (π_old → π_1):", "",
                  "| spec | found | after T1 | after T2 | irrecoverable | retest |", "|---|---|---|---|---|---|"]
        for spec, cols in r["specs"].items():
            lines.append(f"| {spec} | " + " | ".join(_pm(cols[c]) for c in
                                                   ("found", "after_type1", "after_type2", "irrecoverable",
                                                    "retest_found")) + " |")
        text = (f"π_final: D_v {_pm(r['distance'], 2)} (normalised {_pm(r.get('distance_normalised'), 3)}); "
                f"return kept {_pm(r['return_kept'], 3)}")
        if r["corrected"]:  # the baselines ran ([refine] baselines, or `marlrefine baselines`)
            text += ("; corrected % of the recoverable " + ", ".join(f"{k} {_pm(v)}" for k, v in r["corrected"].items())
                     + "; of all (the paper's basis) "
                     + ", ".join(f"{k} {_pm(v)}" for k, v in r.get("corrected_all", {}).items()) + "; env steps "
                     + ", ".join(f"{k} {_pm(v, 0)}" for k, v in r.get("steps", {}).items()))
        lines += ["", text + "."]
        if "clean" in r:
            lines += ["", f"The loop came back clean in {r['clean']} of {r['seeds']} seeds (per seed: "
                          f"{r.get('clean_per_seed')}, refinement rounds {r.get('refinement_rounds_per_seed')}); "
                          f"refinement rounds to clean {_pm(r['rounds_to_clean'])}."]
        if any(k is not None for k in r.get("rounds_kept_per_seed", [])):
            lines += ["", "Round certificates: refinement rounds whose policy was kept, per seed: "
                          + ", ".join("–" if k is None else f"{sum(k)} of {len(k)}" for k in r["rounds_kept_per_seed"])
                          + "."]
        if r.get("cost_seconds", {}).get("n"):
            lines += ["", f"Cost per run: {_pm(r['cost_seconds'])} s, {_pm(r['cost_env_steps'], 0)} env steps counted; "
                          f"refinement env steps per round {_pm(r['refinement_env_steps_per_round'], 0)}."]
        if r.get("certified_any_final", {}).get("n"):
            lines += ["", f"π_final's certified P(any spec fails) {_pm(r['certified_any_final'], 5)}; its interval "
                          f"lies below π_old's in {r['certified_separate']} of {r['seeds']} seeds."]
    if failures:
        lines += ["", "Failed tasks:", ""] + [f"- `{k}`: {v}" for k, v in sorted(failures.items())]
    return "\n".join(lines) + "\n"


def plot_sweep(agg: dict, path: Path) -> Path | None:
    """Box plot of distinct counterexamples per seed: one panel per spec, one box per method."""
    from marlrefine.report.plots import plt, save_figure

    specs = sorted({s for by_spec in agg["falsify"].values() for s in by_spec})
    if not specs:
        return None
    fig, axes = plt.subplots(1, len(specs), figsize=(3.2 * len(specs) + 0.5, 3.4), dpi=120, squeeze=False)
    for ax, spec in zip(axes[0], specs):
        methods = [m for m in agg["falsify"] if spec in agg["falsify"][m]]
        ax.boxplot([agg["falsify"][m][spec]["distinct_per_seed"] for m in methods])
        ax.set_xticks(range(1, len(methods) + 1), methods)
        ax.set_title(spec)
        ax.set_ylabel("distinct counterexamples per seed")
        top = max((max(agg["falsify"][m][spec]["distinct_per_seed"], default=0) for m in methods), default=0)
        ax.set_ylim(-0.05 * max(top, 1), max(top, 1) * 1.1)
    return save_figure(fig, path)


def run_sweep(cfg: Config, policy: str, out: str | Path, seeds: int = 10, methods: Sequence[str] = ("bo",),
              specs: Sequence[str] | None = None, refine: bool = False, parallel: ParallelConfig | None = None,
              progress: bool = True, force: bool = False) -> dict:
    """Run what is left of the sweep on ``parallel`` (default: cfg.parallel), then aggregate.

    One process at a time writes ``out``; ``force`` recomputes tasks finished with other inputs.
    """
    with DirectoryLock(prepare_dir(out), "sweep directory"):
        return _sweep_locked(cfg, policy, Path(out), seeds, methods, specs, refine, parallel, progress, force)


def _sweep_locked(cfg: Config, policy: str, out: Path, seeds: int, methods: Sequence[str],
                  specs: Sequence[str] | None, refine: bool, parallel: ParallelConfig | None, progress: bool,
                  force: bool) -> dict:
    from marlrefine.experiment import check_trained_on, load_policy
    from marlrefine.parallel import TaskFailure, map_tasks
    from marlrefine.progress import progress_bar
    from marlrefine.rl.checkpoint import policy_fingerprint

    if seeds < 1:
        raise ConfigError(f"--seeds must be >= 1, got {seeds}")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise ConfigError(f"unknown method '{bad[0]}'; use some of {', '.join(METHODS)}")
    parallel = parallel or cfg.parallel
    spec_names = list(specs) if specs else [s.name for s in cfg.specs]
    for s in spec_names:
        spec_from(cfg, s)  # unknown names fail here, in one line
    if not (Path(policy) / "meta.json").exists():
        raise ConfigError(f"policy '{policy}' has no meta.json; train one (marlrefine train) or pass --policy DIR")
    check_trained_on(cfg, policy)
    identity = policy_fingerprint(load_policy(policy)[0])
    todo, results = plan_tasks(cfg, str(policy), seeds, methods, spec_names, refine, out, identity, force)
    (out / "config.toml").write_text(cfg.to_toml())
    fn = refine_task if refine else campaign_task
    failures: dict[str, str] = {}
    with progress_bar(f"sweep ({parallel.backend})", total=len(todo) + len(results),
                      enabled=progress) as bar:
        bar.advance(f"{len(results)} already done", n=len(results))

        def on_done(key, value):
            if isinstance(value, TaskFailure):
                failures[key] = value.error
            else:
                results[key] = value
            bar.advance(f"last {key}" + (f"  failed {len(failures)}" if failures else ""))

        map_tasks(fn, todo, parallel, on_done)
    agg = aggregate(results)
    agg["failed"] = failures
    agg["tasks"] = {"done": len(results), "failed": len(failures)}
    write_json(out / "sweep.json", agg)
    (out / "sweep.md").write_text(markdown_table(agg, failures))
    plot_sweep(agg, out / "sweep.png")
    return agg
