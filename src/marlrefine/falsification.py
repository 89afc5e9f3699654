"""Falsify a policy against every spec of a config (paper §3.2, step (1) of §4).

One resumable campaign per spec on the config's ``[falsify]`` method and ``[parallel]``
backend: the stores under ``RUN/falsify/``, ``RUN/counterexamples.json`` (the distinct
counterexamples) and the Fig. 4 plots under ``RUN/figures/``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

from marlrefine.builders import env_from, spec_from, specs_from
from marlrefine.config import Config
from marlrefine.experiment import check_policy_fits, require_specs
from marlrefine.falsify import make_falsifier
from marlrefine.falsify.campaign import CampaignResult, run_campaign, write_counterexamples
from marlrefine.falsify.store import EvaluationStore
from marlrefine.parallel import LocalEvaluator, RayEvaluator, ensure_ray, single_process_env
from marlrefine.progress import progress_bar
from marlrefine.rl.checkpoint import policy_fingerprint
from marlrefine.rl.networks import Policy
from marlrefine.rundir import DirectoryLock, check_name, prepare_dir
from marlrefine.specs import Spec


def falsify_policy(cfg: Config, policy: Policy, run: str | Path, spec_names: Sequence[str] | None = None,
                   progress: bool = True, plots: bool = True) -> dict[str, CampaignResult]:
    """One resumable campaign per spec (cfg.falsify, on the backend of cfg.parallel), stores under
    ``run/falsify/``, ``counterexamples.json`` and the Fig. 4 plots under ``run/figures/``."""
    run = prepare_dir(run)
    require_specs(cfg)
    specs = specs_from(cfg) if not spec_names else [spec_from(cfg, n) for n in spec_names]
    for spec in specs:
        check_name(spec.name, "spec name")
    with DirectoryLock(run / "falsify", "falsification store"):
        return _falsify_locked(cfg, policy, run, specs, progress, plots)


def spec_campaign(evaluator, run: Path, identity: dict, budget: int, bo_options: dict,
                  progress: bool) -> CampaignResult:
    """The resumable campaign of ``evaluator.spec`` in ``run/falsify/<spec>.jsonl``, with a progress
    bar: ``identity`` (method, seed, batch, deterministic, policy, env; in that order) names the store
    beside the spec, and BO (``bo_options``) composes its GPs by the spec's min / max tree."""
    spec, method, seed, batch = evaluator.spec, identity["method"], identity["seed"], identity["batch"]
    store = EvaluationStore(run / "falsify" / f"{spec.name}.jsonl",
                            {"spec": spec.name, "scope": spec.scope, "formula": spec.formula, **identity,
                             **({"bo": bo_options} if method == "bo" else {})})
    options = {**bo_options, "composition": spec.gp_tree} if method == "bo" else {}
    falsifier = make_falsifier(method, evaluator.param_space, seed, **options)
    with progress_bar(f"falsify {spec.name} ({method})", total=budget, enabled=progress) as bar:
        done = [0]

        def on_batch(res):
            bar.advance(f"counterexamples {len(res.violations)}  lowest {res.lowest_robustness:.3g}",
                        n=res.evaluations - done[0])
            done[0] = res.evaluations

        return run_campaign(evaluator, falsifier, store, budget, batch, seed, on_batch)


def _falsify_locked(cfg: Config, policy: Policy, run: Path, specs: list[Spec], progress: bool,
                    plots: bool) -> dict[str, CampaignResult]:
    from marlrefine.report.plots import plot_falsification  # matplotlib: only when plotting

    f = cfg.falsify
    local = cfg.parallel.backend == "local"
    env = env_from(cfg, f.batch) if local else single_process_env(cfg, 1)  # ray: the actors hold the envs
    check_policy_fits(cfg, policy, env=env)
    (run / "config.toml").write_text(cfg.to_toml())
    param = f.plot_param or env.param_space.names[0]
    fingerprint = policy_fingerprint(policy)
    if local:
        evaluator = LocalEvaluator(env, policy, specs[0], f.deterministic)
    else:
        ensure_ray(cfg.parallel)
        evaluator = RayEvaluator(cfg, policy, specs[0], f.batch, f.deterministic, cfg.parallel.workers)
    results = {}
    try:
        for spec in specs:
            identity = {"method": f.method, "seed": f.seed, "batch": f.batch, "deterministic": f.deterministic,
                        "policy": fingerprint, "env": {"id": cfg.env.id, **cfg.env.options}}
            results[spec.name] = spec_campaign(evaluator.with_spec(spec), run, identity, f.budget,
                                               f.bo_options() if f.method == "bo" else {}, progress)
            if plots and results[spec.name].records:
                plot_falsification(results[spec.name].records, param, run / "figures" / f"falsify_{spec.name}.png",
                                   f"{cfg.env.id} / {spec.name}: {f.method}, {results[spec.name].evaluations} evaluations")
    finally:
        evaluator.close()
        space = env.param_space
        # forked env workers inherit the store lock's descriptor: stop them while it is held
        env.close()
    write_counterexamples(run, results, space, f.exclusion_radius)
    return results
