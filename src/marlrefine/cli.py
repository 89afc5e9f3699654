"""The ``marlrefine`` command line.

    marlrefine train CONFIG [--out DIR] [--seed N] [--iterations N]
    marlrefine evaluate --policy DIR [--episodes N] [--seed N] [--exhaustive] [--stochastic] [--json FILE]
    marlrefine falsify --policy DIR [--config CONFIG] [--spec NAME|all] [--method bo|random|sobol]
                       [--budget 200] [--batch 8] [--seed 0] [--backend local|ray] --out RUN
    marlrefine certify --policy DIR [--config CONFIG] [--method auto|exact|mc|is] [--samples N]
                       [--hints RUN] --out DIR
    marlrefine run CONFIG [--out RUN] [--backend local|ray] [--force]
    marlrefine sweep CONFIG --seeds 10 [--methods bo,random,sobol] [--specs A,B] [--refine]
                     [--backend local|ray] [--address auto|HOST:PORT] [--workers N] --out DIR
    marlrefine refine --run RUN [--policy DIR] [--config CONFIG]
    marlrefine baselines RUN
    marlrefine explain RUN [--policy DIR] [--samples 200]
    marlrefine report RUN
    marlrefine check-env CONFIG [--copies 4] [--seed 0]
    marlrefine import sb3 MODEL.zip --config CONFIG --out DIR
    marlrefine export --policy DIR --format onnx --out FILE

Bad input ends with one line ``marlrefine: error: ...`` naming the problem
and the fix, and exit status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys
from pathlib import Path

import numpy as np

from marlrefine.builders import env_from, spec_from, specs_from
from marlrefine.errors import ConfigError, MarlrefineError
from marlrefine.falsify.base import METHODS


def _overridden(cfg, section: str, **values):
    """cfg with the given (non-None) values of one section replaced, validated again."""
    from marlrefine.config import parse_config

    values = {k: v for k, v in values.items() if v is not None}
    if not values:
        return cfg
    data = cfg.to_dict()
    data[section] = {**data[section], **values}
    return parse_config(data, cfg.source)


def _with_parallel(cfg, args):
    """cfg with the --backend / --workers / --address flags applied."""
    return _overridden(cfg, "parallel", backend=getattr(args, "backend", None),
                       workers=getattr(args, "workers", None), address=getattr(args, "address", None))


def _config_for_policy(args, trained_cfg, policy):
    """The policy's own config, or ``--config`` (same env, same spaces) for its specs and options."""
    from marlrefine.config import load_config
    from marlrefine.experiment import check_policy_fits, check_trained_on

    if not args.config:
        return trained_cfg
    cfg = load_config(args.config)
    check_trained_on(cfg, args.policy)
    check_policy_fits(cfg, policy, f"policy '{args.policy}'")
    return cfg


def _positive(flag: str, value: int | None) -> None:

    if value is not None and value < 1:
        raise ConfigError(f"{flag} must be >= 1, got {value}")


def cmd_train(args: argparse.Namespace) -> int:
    from marlrefine.config import load_config
    from marlrefine.experiment import train_policy
    from marlrefine.rundir import prepare_dir

    cfg = _overridden(load_config(args.config), "train", seed=args.seed, iterations=args.iterations)
    out = prepare_dir(args.out or f"runs/{Path(args.config).stem}/policy")
    command = "marlrefine " + " ".join(sys.argv[1:]) if argv_is_cli() else None
    _, _, meta = train_policy(cfg, out, progress=not args.quiet, command=command, init=args.init)
    if meta["mean_return"] is None:
        print(f"no iterations trained ({meta['iterations']}): the checkpoint holds freshly initialised networks")
    else:
        print(f"trained {meta['iterations']} iterations, {meta['steps']} env steps in {meta['train_seconds']} s; "
              f"final mean return {meta['mean_return']:.3f}, success {meta['success_rate']:.1%}")
    print(f"checkpoint: {out}/ (actor.pt, critic.pt, meta.json, train_log.csv, learning_curve.png, config.toml)")
    return 0


def argv_is_cli() -> bool:
    return Path(sys.argv[0]).name in ("marlrefine", "cli.py", "__main__.py")


def cmd_evaluate(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from marlrefine.experiment import evaluate_policy, load_policy
    from marlrefine.rundir import prepare_parent, write_json

    _positive("--episodes", args.episodes)
    if args.json:
        prepare_parent(args.json, "--json")
    policy, _, trained_cfg, meta = load_policy(args.policy)
    cfg = _config_for_policy(args, trained_cfg, policy)  # another config's specs, e.g. to calibrate thresholds
    params = cfg.probe_env.param_space.enumerate() if args.exhaustive else None
    ev = evaluate_policy(cfg, policy, params=params, episodes=args.episodes, seed=args.seed,
                         deterministic=not args.stochastic)
    n = len(ev.returns)
    console = Console()
    table = Table(title=f"{cfg.env.id}: {n} episodes ({'all valid starts' if args.exhaustive else 'nominal starts'}, "
                        f"{'stochastic' if args.stochastic else 'deterministic'} actions)")
    table.add_column("metric")
    table.add_column("value", justify="right")
    table.add_row("mean team return", f"{ev.returns.mean():.3f} ± {ev.returns.std():.3f}")
    table.add_row("task success rate", f"{ev.success.mean():.1%}")
    table.add_row("mean episode length", f"{ev.lengths.mean():.1f}")
    for name, v in ev.violated.items():
        table.add_row(f"violation rate '{name}'", f"{v.mean():.1%} ({int(v.sum())}/{n})")
        q = np.percentile(ev.specs[name].robustness, [1, 10, 50])
        table.add_row("  robustness p1 / p10 / median", f"{q[0]:.3g} / {q[1]:.3g} / {q[2]:.3g}")
    for name, v in ev.task.items():
        table.add_row(f"task: {name} mean / median / p10",
                      f"{np.mean(v):.3g} / {np.median(v):.3g} / {np.percentile(v, 10):.3g}")
    result = {"policy": str(args.policy), "episodes": n, "exhaustive": bool(args.exhaustive),
              "deterministic": not args.stochastic, "mean_return": float(ev.returns.mean()),
              "std_return": float(ev.returns.std()), "success_rate": float(ev.success.mean()),
              "violation_rate": {k: float(v.mean()) for k, v in ev.violated.items()},
              "robustness_percentiles_1_10_50": {k: np.percentile(s.robustness, [1, 10, 50]).tolist()
                                                 for k, s in ev.specs.items()},
              "task": {name: {"median": float(np.median(v)), "p10": float(np.percentile(v, 10)),
                              "mean": float(np.mean(v))} for name, v in ev.task.items()}}
    if args.exhaustive and hasattr(cfg.probe_env, "exact_solution"):
        sol = cfg.probe_env.exact_solution(specs_from(cfg))
        key = {tuple(p): k for k, p in enumerate(sol.params)}
        order = np.array([key[tuple(p)] for p in ev.params])
        reach = sol.goal_reachable[order]
        label = sol.label[order]
        rate = float(ev.success[reach].mean()) if reach.any() else None
        table.add_row("goal reached | a goal path exists",
                      f"{'n/a' if rate is None else f'{rate:.1%}'} ({int(ev.success[reach].sum())}/{int(reach.sum())})")
        any_violation = np.any(list(ev.violated.values()), axis=0)
        planned = np.isin(label, ["type1", "type2"])  # a violation-free plan exists
        table.add_row("violated | a violation-free plan exists", f"{int((any_violation & planned).sum())} of "
                      f"{int(planned.sum())} starts")
        for cls, cnt in sol.counts().items():
            m = label == cls
            if m.any():
                table.add_row(f"  exact class {cls}", f"{cnt} starts, success {ev.success[m].mean():.1%}, "
                              f"violated {int(any_violation[m].sum())}")
        result["goal_rate_given_reachable"] = rate
        result["exact_classes"] = sol.counts()
        result["violated_given_plan"] = int((any_violation & planned).sum())
        result["success_by_class"] = {c: float(ev.success[label == c].mean()) for c in sol.counts() if (label == c).any()}
    console.print(table)
    if args.json:
        write_json(args.json, result)
    return 0


def cmd_falsify(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from marlrefine.experiment import load_policy, require_specs
    from marlrefine.falsification import falsify_policy
    from marlrefine.falsify.campaign import distinct_counterexamples
    from marlrefine.rundir import DirectoryLock

    policy, _, trained_cfg, _ = load_policy(args.policy)
    cfg = _overridden(_config_for_policy(args, trained_cfg, policy), "falsify", method=args.method,
                      budget=args.budget, batch=args.batch, seed=args.seed)
    cfg = _with_parallel(cfg, args)
    names = None if args.spec in (None, "all") else [spec_from(cfg, args.spec).name]
    require_specs(cfg)
    with DirectoryLock(args.out):
        results = falsify_policy(cfg, policy, args.out, names, progress=not args.quiet)
    space = cfg.probe_env.param_space
    table = Table(title=f"falsification of {args.policy} ({cfg.falsify.method}, seed {cfg.falsify.seed})")
    for col in ("spec", "evaluations", "counterexamples", "distinct", "lowest robustness", "evals to first"):
        table.add_column(col, justify="right" if col != "spec" else "left")
    for name, res in results.items():
        first = res.first_counterexample
        table.add_row(name, str(res.evaluations), str(len(res.violations)),
                      str(len(distinct_counterexamples(res.records, space, cfg.falsify.exclusion_radius))),
                      f"{res.lowest_robustness:.4g}", "-" if first is None else str(first))
    Console().print(table)
    print(f"stores: {args.out}/falsify/*.jsonl; counterexamples: {args.out}/counterexamples.json; "
          f"figures: {args.out}/figures/")
    return 0


def cmd_certify(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from marlrefine.certify.campaign import certify_policy
    from marlrefine.experiment import load_policy
    from marlrefine.report.markdown import FLOOR_TEXT

    policy, _, trained_cfg, _ = load_policy(args.policy)
    _positive("--samples", args.samples)
    cfg = _overridden(_config_for_policy(args, trained_cfg, policy), "certify", method=args.method,
                      samples=args.samples, seed=args.seed)
    hints = None
    if args.hints:
        from marlrefine.certify.campaign import falsification_hints

        if not (Path(args.hints) / "falsify").is_dir():
            raise ConfigError(f"--hints '{args.hints}' has no falsify/ directory; pass the --out of a "
                              f"'marlrefine falsify' or 'run' of this policy")
        hints = falsification_hints(Path(args.hints), names=cfg.probe_env.param_space.names)
    sequential = None
    if (args.below is None) != (args.max_samples is None):
        raise ConfigError("--below and --max-samples go together: stages of --samples rollouts until the interval "
                          "lies below --below, at most --max-samples")
    if args.below is not None:
        from marlrefine.certify.campaign import Sequential
        from marlrefine.config import MAX_CERTIFY_SAMPLES

        if args.max_samples > MAX_CERTIFY_SAMPLES:
            raise ConfigError(f"--max-samples must be at most {MAX_CERTIFY_SAMPLES:,}, got {args.max_samples}")
        sequential = Sequential(float(args.below), int(args.max_samples))
    cert = certify_policy(cfg, policy, args.out, progress=not args.quiet, hints=hints, sequential=sequential)
    stop = cert.pop("sequential", None)
    table = Table(title=f"violation probability of {args.policy} over the parameter box (uniform), 95 % interval")
    for col in ("spec", "p", "interval", "violations", "rollouts", "method"):
        table.add_column(col, justify="right" if col != "spec" else "left")
    for name, c in cert.items():
        table.add_row(name, f"{c['p']:.4g}", f"[{c['low']:.4g}, {c['high']:.4g}]", str(c["violations"]),
                      f"{c['rollouts']}" + (f" ({c['estimated_from']} in the estimate)"
                                            if c["estimated_from"] != c["rollouts"] else ""), c["method"])
    Console().print(table)
    if "floor" in cert:
        print(f"floor: {FLOOR_TEXT}")
    if stop is not None:
        from marlrefine.report.markdown import sequential_text

        print(f"{sequential_text(stop, cert['any']['rollouts'])} (95 % over the looks planned)")
    print(f"certificate: {args.out}/certificate.json; rollouts: {args.out}/certify/rollouts.jsonl")
    return 0


def _print_summary(metrics: dict, run: Path) -> None:
    from rich.console import Console
    from rich.table import Table

    from marlrefine.report.markdown import figures_text, worse_than_old_text

    first, final = metrics["first_pass"], metrics["final"]
    table = Table(title=f"{metrics['env']}: first pass, counterexamples of π_old before and after round 0 (π_1)")
    for col in ("spec", "found", "distinct", "after T1", "after T2", "irrecoverable", "retest of π_1 (recoverable)"):
        table.add_column(col, justify="right" if col != "spec" else "left")
    for name, s in first["specs"].items():
        table.add_row(name, str(s["found"]), str(s["distinct"]), str(s["after_type1"]), str(s["after_type2"]),
                      str(s["irrecoverable"]), f"{s['retest_found']} ({s['retest_recoverable']})")
    Console().print(table)
    print(f"π_1 (first pass): {figures_text(first, 'π_1')}")
    if metrics["baselines"]:
        print("corrected A/B/C (of the recoverable / of all): " + " / ".join(
            f"{k} {b['corrected_pct']:.1f}% / {b.get('corrected_pct_all', float('nan')):.1f}%"
            for k, b in metrics["baselines"].items()))
    loop = metrics.get("loop") or {}
    if loop.get("rounds"):
        per_round = "; ".join(f"π_{r['round']}: {r['recoverable']} recoverable"
                              + (f" (confirmation {r['confirm']['recoverable']})" if r.get("confirm") else "")
                              for r in loop["rounds"])
        print(f"loop: {'clean' if loop['clean'] else 'not clean'} after {loop['refinement_rounds']} refinement "
              f"round(s) of at most {loop['max_rounds']} ({per_round}); final policy {run}/{loop['final']} "
              f"(π_{loop.get('final_round')})"
              + (f"; {len(loop['unresolved'])} unresolved" if loop.get("unresolved") else ""))
    print(f"π_final = π_{final['index']} ({run}/{final['policy']}): {figures_text(final, 'π_final')}")
    if (warning := worse_than_old_text(metrics.get("certificate"))) is not None:
        print(warning)
    print(f"report: {run}/report.md  metrics: {run}/metrics.json  counterexamples: {run}/counterexamples.json")


def cmd_run(args: argparse.Namespace) -> int:
    from marlrefine.config import load_config
    from marlrefine.pipeline import run_pipeline

    cfg = _with_parallel(load_config(args.config), args)
    out = Path(args.out or f"runs/{Path(args.config).stem}")
    metrics = run_pipeline(cfg, out, progress=not args.quiet, force=args.force)
    _print_summary(metrics, out)
    return 0


def cmd_refine(args: argparse.Namespace) -> int:
    from marlrefine.config import load_config
    from marlrefine.falsification import require_refinable
    from marlrefine.pipeline import require_counterexamples, run_pipeline

    run = Path(args.run)
    require_counterexamples(run)  # before reading the run's config.toml
    if not args.policy:
        require_refinable(run)
    cfg = load_config(args.config or run / "config.toml")
    if args.policy:
        cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, policy=args.policy))
    metrics = run_pipeline(cfg, run, progress=not args.quiet, falsify=False, force=args.force)
    _print_summary(metrics, run)
    return 0


def cmd_baselines(args: argparse.Namespace) -> int:
    from marlrefine.config import load_config
    from marlrefine.pipeline import require_counterexamples, run_pipeline

    run = Path(args.run)
    require_counterexamples(run)
    if not (run / "config.toml").is_file():
        raise ConfigError(f"'{run}' has no config.toml; pass the directory of a `marlrefine run`")
    cfg = _overridden(load_config(run / "config.toml"), "refine", baselines=True)
    metrics = run_pipeline(cfg, run, progress=not args.quiet, falsify=False)
    _print_summary(metrics, run)
    return 0


MAX_EXPLAIN_SAMPLES = 100_000


def cmd_explain(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from marlrefine.config import load_config
    from marlrefine.explain import explain_run
    from marlrefine.rl.checkpoint import load_checkpoint
    from marlrefine.rundir import DirectoryLock, read_json

    run = Path(args.run)
    if not (run / "falsify").is_dir() and not (run / "certify").is_dir():
        raise ConfigError(f"'{run}' has no falsify/ or certify/ directory; pass the --out of `marlrefine run`, "
                          f"`falsify` or `certify`")
    _positive("--samples", args.samples)
    if args.samples > MAX_EXPLAIN_SAMPLES:
        raise ConfigError(f"--samples must be at most {MAX_EXPLAIN_SAMPLES:,} rollouts per rule, got {args.samples}")
    config = Path(args.config) if args.config else run / "config.toml"
    if not config.is_file():
        raise ConfigError(f"'{run}' has no config.toml; pass --config CONFIG (the config it was made with)")
    cfg = load_config(config)
    metrics = read_json(run / "metrics.json", "rerun the run") if (run / "metrics.json").exists() else {}
    old = args.policy or (metrics.get("policy") if isinstance(metrics, dict) else None) or cfg.run.policy
    if not old and (run / "policies" / "old").is_dir():
        old = str(run / "policies" / "old")
    arch = None
    policies = {}
    for name, directory in (("old", old), ("final", run / "policies" / "final")):
        if directory and (Path(directory).is_dir() or directory == args.policy):  # a given --policy must load
            policies[name] = load_checkpoint(directory, expect=arch)[0]
            arch = policies[name].arch
    with DirectoryLock(run):
        out = explain_run(run, cfg, policies, samples=args.samples, seed=args.seed, progress=not args.quiet)
        if (run / "metrics.json").exists():
            from marlrefine.report.markdown import write_report
            write_report(run)
    space = cfg.probe_env.param_space
    if not any(s["failures"] for s in out["specs"].values()):
        print(f"no failure mode to explain: no evaluation in '{run}' violated a spec")
        return 0
    table = Table(title=f"failure modes in {run} (rates: failures inside the box, 95 % interval)")
    for col in ("rule", "volume", "of failures", "precision", "recall", *(f"π_{k}" for k in policies)):
        table.add_column(col, justify="left" if col == "rule" else "right")

    def pct(x: float | None) -> str:
        return "–" if x is None else f"{100 * x:.3g} %"

    for spec, s in out["specs"].items():
        for r in s["rules"]:
            rates = [f"{pct(v['p'])} [{pct(v['low'])}, {pct(v['high'])}]" for v in r["rates"].values()]
            table.add_row(r["rule"], pct(r["volume"]), pct(r["failures_share"]), pct(r["precision"]), pct(r["recall"]),
                          *rates)
        if not s["rules"] and s["failures"]:
            table.add_row(f"{spec}: {s['failures']} failures, no rule found", "", "", "", "", *([""] * len(policies)))
    Console().print(table)
    held = {r["held_back"] for s in out["specs"].values() for r in s["rules"]}
    print(f"precision and recall on: {', '.join(sorted(held)) or '–'} (exhaustive: every valid start; split: the 30 % "
          f"of the evaluations held back); {space.dim} parameters; written {run}/explain.json")
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from marlrefine.config import load_config
    from marlrefine.sweep import run_sweep

    if args.baselines and not args.refine:
        raise ConfigError("--baselines adds the paper's baselines A and B to whole runs: pass --refine too")
    cfg = _overridden(_with_parallel(load_config(args.config), args), "falsify", budget=args.budget)
    cfg = _overridden(cfg, "refine", baselines=True if args.baselines else None)
    policy = args.policy or cfg.run.policy
    if not policy:
        raise ConfigError("no policy: pass --policy DIR or set [run] policy in the config")
    methods = [m.strip() for m in args.methods.split(",") if m.strip()]
    specs = [s.strip() for s in args.specs.split(",") if s.strip()] if args.specs else None
    agg = run_sweep(cfg, policy, args.out, args.seeds, methods, specs, args.refine, progress=not args.quiet,
                    force=args.force)
    print((Path(args.out) / "sweep.md").read_text(), end="")
    print(f"sweep: {args.out}/sweep.json  {args.out}/sweep.md  {args.out}/sweep.png"
          + (f"  ({agg['tasks']['failed']} tasks failed; rerun to retry them)" if agg["tasks"]["failed"] else ""))
    return 1 if agg["tasks"]["failed"] else 0


def _parallel_flags(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--backend", choices=("local", "ray"), help="override parallel.backend (default local)")
    parser.add_argument("--workers", type=int, help="Ray actors / concurrent tasks (default parallel.workers = 2)")
    parser.add_argument("--address", help="join a running Ray cluster: auto or HOST:PORT (default: start one here)")


def cmd_check_env(args: argparse.Namespace) -> int:
    """The config's env against the VecEnv contract (marlrefine.envs.check), one line per check."""
    from marlrefine.config import load_config
    from marlrefine.envs.check import check_vec_env

    cfg = load_config(args.config)
    env = env_from(cfg, args.copies)
    try:
        passed = check_vec_env(env, seed=args.seed)
    finally:
        env.close()
    for name in passed:
        print(f"ok  {name}")
    print(f"{cfg.env.id}: the env keeps the VecEnv contract ({len(passed)} checks, {args.copies} copies)")
    return 0


def cmd_import(args: argparse.Namespace) -> int:
    """A policy trained elsewhere as a marlrefine checkpoint (``import sb3 MODEL.zip``)."""
    from marlrefine.config import load_config
    from marlrefine.sb3 import import_sb3

    cfg = load_config(args.config)
    out = import_sb3(args.model, cfg, args.out,
                     command=f"marlrefine import sb3 {args.model} --config {args.config} --out {args.out}")
    print(f"checkpoint: {out}/ (actor.pt, critic.pt, meta.json); falsify or refine it with --policy {out}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    """A checkpoint's deterministic actor to a file another runtime executes (``--format onnx``)."""
    try:
        import onnx  # noqa: F401

        from marlrefine.export import export_onnx
    except ImportError:
        raise ConfigError("export --format onnx needs the onnx extra: pip install 'marlrefine[onnx]'") from None
    out = export_onnx(args.policy, args.out)
    print(f"wrote {out}: input 'obs' (batch, agents, obs_dim) float32 -> output 'actions' (deterministic)")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    from marlrefine.report.markdown import write_report

    run = Path(args.run)
    if not (run / "metrics.json").exists():
        raise ConfigError(f"'{run}' has no metrics.json; run `marlrefine run CONFIG --out {run}` first")
    print(f"wrote {write_report(run)}")
    return 0


FORCE_HELP = ("recompute the phases whose inputs (config, specs, policy) changed since they ran, "
              "instead of refusing (see docs/run-directories.md)")


def build_parser() -> argparse.ArgumentParser:
    from marlrefine import __version__

    p = argparse.ArgumentParser(prog="marlrefine",
                                description="Find and remove safety counterexamples in cooperative MARL policies.")
    p.add_argument("--version", action="version", version=f"marlrefine {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    t = sub.add_parser("train", help="train a MAPPO policy from a config")
    t.add_argument("config", help="TOML config, e.g. configs/gridworld.toml")
    t.add_argument("--out", help="checkpoint directory (default runs/<config>/policy)")
    t.add_argument("--seed", type=int, help="override train.seed")
    t.add_argument("--iterations", type=int, help="override train.iterations")
    t.add_argument("--quiet", action="store_true", help="no progress bar")
    t.add_argument("--init", help="continue from this checkpoint (weights, value normaliser, log)")
    t.set_defaults(func=cmd_train)

    e = sub.add_parser("evaluate", help="mean return, task success and violation rate per spec")
    e.add_argument("--policy", required=True, help="checkpoint directory")
    e.add_argument("--episodes", type=int, default=100, help="nominal episodes (default 100)")
    e.add_argument("--config", help="evaluate the specs of this config instead of the policy's own")
    e.add_argument("--seed", type=int, default=0,
                   help="seed of the nominal starts and episode seeds (default 0); --exhaustive: the first episode seed")
    e.add_argument("--exhaustive", action="store_true", help="every valid start (integer parameter spaces only)")
    e.add_argument("--stochastic", action="store_true", help="sample actions instead of the deterministic mode")
    e.add_argument("--json", help="also write the numbers to this JSON file")
    e.set_defaults(func=cmd_evaluate)

    f = sub.add_parser("falsify", help="search initial conditions for counterexamples (BO, random, Sobol)")
    f.add_argument("--policy", required=True, help="checkpoint directory")
    f.add_argument("--config", help="config with the specs and [falsify] options (default: the policy's own)")
    f.add_argument("--spec", default="all", help="spec name or 'all' (default)")
    f.add_argument("--method", choices=METHODS, help="override falsify.method (default bo)")
    f.add_argument("--budget", type=int, help="evaluations per spec (default: the config's falsify.budget)")
    f.add_argument("--batch", type=int, help="evaluations per rollout / BO q (default: the config's falsify.batch)")
    f.add_argument("--seed", type=int, help="override falsify.seed (default 0)")
    f.add_argument("--out", required=True, help="run directory; re-running the same command resumes it")
    f.add_argument("--quiet", action="store_true", help="no progress bar")
    _parallel_flags(f)
    f.set_defaults(func=cmd_falsify)

    c = sub.add_parser("certify", help="violation probability over the whole parameter box, with 95 %% intervals")
    c.add_argument("--policy", required=True, help="checkpoint directory")
    c.add_argument("--config", help="config with the specs and [certify] options (default: the policy's own)")
    c.add_argument("--samples", type=int, help="rollouts (default: the config's certify.samples, 1000)")
    c.add_argument("--method", choices=("auto", "exact", "mc", "is"),
                   help="exact enumeration (finite spaces), plain Monte Carlo with Clopper-Pearson intervals, or "
                        "cross-entropy importance sampling; auto (default): exact where finite, else is")
    c.add_argument("--seed", type=int, help="override certify.seed (default 0)")
    c.add_argument("--below", type=float, help="sequential (method mc): add stages of --samples rollouts until "
                   "P(any)'s upper bound lies below this, e.g. another policy's lower bound")
    c.add_argument("--max-samples", type=int, help="sequential: the rollouts it may spend at most")
    c.add_argument("--hints", help="a falsification run directory (falsify/<spec>.jsonl) of this policy: 'is' "
                                   "starts its proposals at its lowest-robustness points")
    c.add_argument("--out", required=True, help="output directory; re-running the same command resumes it")
    c.add_argument("--quiet", action="store_true", help="no progress bar")
    c.set_defaults(func=cmd_certify)

    r = sub.add_parser("run", help="the whole loop: train/load, falsify, refine (Type-1, Type-2), baselines, retest, report")
    r.add_argument("config", help="TOML config; [run] policy = DIR loads π_old instead of training it")
    r.add_argument("--out", help="run directory (default runs/<config>); re-running continues it")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    r.add_argument("--force", action="store_true", help=FORCE_HELP)
    _parallel_flags(r)
    r.set_defaults(func=cmd_run)

    sw = sub.add_parser("sweep", help="falsification campaigns (or whole runs) over seeds x methods x specs, aggregated")
    sw.add_argument("config", help="TOML config ([run] policy = DIR, or pass --policy)")
    sw.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1 (default 10)")
    sw.add_argument("--methods", default="bo", help="comma-separated: bo,random,sobol (default bo)")
    sw.add_argument("--specs", help="comma-separated spec names (default: all)")
    sw.add_argument("--budget", type=int, help="override falsify.budget")
    sw.add_argument("--refine", action="store_true", help="the whole `marlrefine run` per seed instead")
    sw.add_argument("--baselines", action="store_true",
                    help="with --refine: also the paper's baselines A and B in every run (Fig. 5; [refine] baselines)")
    sw.add_argument("--policy", help="policy checkpoint (default [run] policy)")
    sw.add_argument("--out", required=True, help="sweep directory; re-running skips the finished runs")
    sw.add_argument("--quiet", action="store_true", help="no progress bar")
    sw.add_argument("--force", action="store_true", help=FORCE_HELP)
    _parallel_flags(sw)
    sw.set_defaults(func=cmd_sweep)

    rf = sub.add_parser("refine", help="refine on an existing run's counterexamples (after `falsify --out RUN`)")
    rf.add_argument("--run", required=True, help="run directory with counterexamples.json")
    rf.add_argument("--policy", help="π_old checkpoint the counterexamples were found on")
    rf.add_argument("--config", help="config (default RUN/config.toml)")
    rf.add_argument("--quiet", action="store_true", help="no progress bars")
    rf.add_argument("--force", action="store_true", help=FORCE_HELP)
    rf.set_defaults(func=cmd_refine)

    ce = sub.add_parser("check-env", help="check the config's env against the VecEnv contract (shapes, params, "
                                          "determinism, snapshot/restore)")
    ce.add_argument("config", help="the config whose env (built in or [env] factory) to check")
    ce.add_argument("--copies", type=int, default=4, help="env copies to check (default 4)")
    ce.add_argument("--seed", type=int, default=0, help="seed of the drawn starts and actions (default 0)")
    ce.set_defaults(func=cmd_check_env)

    im = sub.add_parser("import", help="a policy trained elsewhere as a checkpoint: import sb3 MODEL.zip")
    im.add_argument("kind", choices=["sb3"], help="sb3: a Stable-Baselines3 PPO MlpPolicy (SuperSuit parameter sharing)")
    im.add_argument("model", help="the .zip that model.save() wrote")
    im.add_argument("--config", required=True, help="the config of the env it was trained on")
    im.add_argument("--out", required=True, help="the checkpoint directory to write")
    im.set_defaults(func=cmd_import)

    ex = sub.add_parser("export", help="a policy's deterministic actor as an ONNX file")
    ex.add_argument("--policy", required=True, help="checkpoint directory")
    ex.add_argument("--format", choices=["onnx"], default="onnx", help="the file format (default onnx)")
    ex.add_argument("--out", required=True, help="the file to write, e.g. policy.onnx")
    ex.set_defaults(func=cmd_export)

    bl = sub.add_parser("baselines", help="add the paper's baselines A and B (Fig. 5) to a finished run")
    bl.add_argument("run", help="run directory of a `marlrefine run` (or `refine`)")
    bl.add_argument("--quiet", action="store_true", help="no progress bars")
    bl.set_defaults(func=cmd_baselines)

    xp = sub.add_parser("explain", help="where each spec fails, as a few readable rules with their failure rates")
    xp.add_argument("run", help="the --out of `marlrefine run`, `falsify` or `certify`")
    xp.add_argument("--config", help="the config it was made with (default RUN/config.toml)")
    xp.add_argument("--policy", help="π_old, to rate the rules under (default: the run's)")
    xp.add_argument("--samples", type=int, default=200, help="rollouts per rule and policy for its rate (default 200)")
    xp.add_argument("--seed", type=int, default=0, help="seed of the held-back split and the rate rollouts (default 0)")
    xp.add_argument("--quiet", action="store_true", help="no progress bar")
    xp.set_defaults(func=cmd_explain)

    rp = sub.add_parser("report", help="rebuild RUN/report.md and its figures")
    rp.add_argument("run", help="run directory")
    rp.set_defaults(func=cmd_report)
    return p


def main(argv: list[str] | None = None) -> int:
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("MUJOCO_GL", "egl")
    parser = build_parser()
    args = parser.parse_args(argv)
    log = logging.getLogger("marlrefine")
    if not log.handlers:  # notes (a cut torn line, a recomputed phase) as one line each on stderr
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(logging.Formatter("marlrefine: %(message)s"))
        log.addHandler(handler)
        log.propagate = False
    try:
        # small MLPs: one torch thread is as fast and does not fight the env workers or a second
        # job for the cores (two threads per process slowed a concurrent run several-fold here)
        threads = os.environ.get("MARLREFINE_THREADS", "1")
        if not threads.isdigit() or int(threads) < 1:
            raise ConfigError(f"MARLREFINE_THREADS must be a positive integer, got '{threads}'")
        import torch
        torch.set_num_threads(int(threads))
        torch.use_deterministic_algorithms(True)  # docs/numerics.md
        return args.func(args)
    except MarlrefineError as e:  # every user-facing error: one line
        print(f"marlrefine: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # a file system refusal that no check above foresaw: still one line
        where = f" '{e.filename}'" if e.filename else ""
        print(f"marlrefine: error: cannot write or read{where}: {e.strerror or e}; check the path and its "
              f"permissions", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("marlrefine: interrupted; finished checkpoints and logs are kept", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
