"""Falsify a policy against every spec (paper §3.2, step (1) of §4): the one entry point.

- :func:`falsify_policy`: a marlrefine policy against the specs of a config, on its ``[falsify]``
  method and ``[parallel]`` backend (what ``marlrefine falsify`` and ``run`` call);
- :func:`falsify`: any callable from observations to actions on any VecEnv, from Python::

      from marlrefine.falsification import falsify
      results = falsify(my_policy, env, specs, method="bo", budget=200, seed=0, out="runs/mine")

  ``my_policy(obs)`` maps observations (B, M, O) to actions (B, M[, A]) (integer actions for a
  Discrete space); nothing else of it is read, so it can be SB3, a hand-written controller or an
  ONNX session. Refinement changes a policy's weights, so it needs a marlrefine checkpoint;
  :func:`require_refinable` says so in one line.

Both run one resumable campaign per spec (:func:`open_campaign`, :func:`campaigns_with_progress`)
and write the same files: the stores under ``RUN/falsify/``, ``RUN/counterexamples.json`` (the
distinct counterexamples) and, for a config's policy, the Fig. 4 plots under ``RUN/figures/``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from gymnasium import spaces

from marlrefine.builders import env_from, spec_from, specs_from
from marlrefine.config import Config
from marlrefine.envs.base import EnvError, ParamSpace, VecEnv
from marlrefine.experiment import check_policy_fits, require_specs
from marlrefine.falsify import make_falsifier
from marlrefine.falsify.campaign import (
    Campaign,
    CampaignResult,
    Evaluate,
    one_rollout,
    run_campaigns,
    write_counterexamples,
)
from marlrefine.falsify.store import EvaluationStore
from marlrefine.parallel import RayEvaluator, ensure_ray
from marlrefine.progress import progress_bar
from marlrefine.rl.checkpoint import policy_fingerprint
from marlrefine.rl.networks import Policy
from marlrefine.rundir import DirectoryLock, check_name, prepare_dir, write_json
from marlrefine.specs import Spec

if TYPE_CHECKING:
    import torch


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


def stored_bo_options(bo_options: dict[str, Any]) -> dict[str, Any]:
    """BO's options as a store's identity names them: ``"qlogei"``, the only acquisition before the
    option existed, is left out, so that the stores made then still resume."""
    return {k: v for k, v in bo_options.items() if not (k == "acquisition" and v == "qlogei")}


def open_campaign(spec: Spec, space: ParamSpace, run: Path, identity: dict[str, Any], budget: int,
                  bo_options: dict[str, Any]) -> Campaign:
    """The resumable campaign of ``spec`` in ``run/falsify/<spec>.jsonl``: ``identity`` (method,
    seed, batch, deterministic, policy, env; in that order) names the store beside the spec, and
    BO (``bo_options``) composes its GPs by the spec's min / max tree."""
    method, seed, batch = identity["method"], identity["seed"], identity["batch"]
    store = EvaluationStore(run / "falsify" / f"{spec.name}.jsonl",
                            {"spec": spec.name, "scope": spec.scope, "formula": spec.formula, **identity,
                             **({"bo": stored_bo_options(bo_options)} if method == "bo" else {})})
    options = {**bo_options, "composition": spec.gp_tree} if method == "bo" else {}
    return Campaign(spec, make_falsifier(method, space, seed, **options), store, budget, batch, seed)


def campaigns_with_progress(campaigns: list[Campaign], evaluate: Evaluate, progress: bool) -> dict[str, CampaignResult]:
    """Every spec's campaign run to its end by :func:`run_campaigns` (each round's batches scored
    by ``evaluate``), with one progress bar; the results by spec."""
    method = campaigns[0].falsifier.method
    with progress_bar(f"falsify {len(campaigns)} spec{'s' if len(campaigns) > 1 else ''} ({method})",
                      total=sum(c.budget for c in campaigns), enabled=progress) as bar:
        done = {c.spec.name: 0 for c in campaigns}

        def on_batch(res: CampaignResult) -> None:
            bar.advance("counterexamples " + "  ".join(f"{c.spec.name} {len(c.result.violations)}" for c in campaigns),
                        n=res.evaluations - done[res.spec])
            done[res.spec] = res.evaluations

        run_campaigns(campaigns, evaluate, on_batch)
    return {c.spec.name: c.result for c in campaigns}


def _falsify_locked(cfg: Config, policy: Policy, run: Path, specs: list[Spec], progress: bool,
                    plots: bool) -> dict[str, CampaignResult]:
    from marlrefine.report.plots import plot_falsification  # matplotlib: only when plotting

    f = cfg.falsify
    local = cfg.parallel.backend == "local"
    # local: every spec's batch in one rollout; ray: the actors hold the envs
    env = env_from(cfg, f.batch * len(specs)) if local else cfg.probe_env
    check_policy_fits(cfg, policy, env=env)
    (run / "config.toml").write_text(cfg.to_toml())
    space = env.param_space
    param = f.plot_param or space.names[0]
    identity = {"method": f.method, "seed": f.seed, "batch": f.batch, "deterministic": f.deterministic,
                "policy": policy_fingerprint(policy), "env": {"id": cfg.env.id, **cfg.env.options}}
    bo_options = f.bo_options() if f.method == "bo" else {}
    campaigns = [open_campaign(spec, space, run, identity, f.budget, bo_options) for spec in specs]
    try:
        if local:
            results = campaigns_with_progress(campaigns, one_rollout(env, policy, f.deterministic), progress)
        else:
            ensure_ray(cfg.parallel)
            actors = RayEvaluator(cfg, policy, specs[0], f.batch, f.deterministic, cfg.parallel.workers)
            by_spec = {spec.name: actors.with_spec(spec) for spec in specs}
            try:  # each batch split over the actors
                results = campaigns_with_progress(
                    campaigns, lambda batches: [by_spec[c.spec.name].evaluate(p, sd) for c, p, sd in batches], progress)
            finally:
                actors.close()
    finally:
        # forked env workers inherit the store lock's descriptor: stop them while it is held
        env.close()
    if plots:
        for name, res in results.items():
            if res.records:
                plot_falsification(res.records, param, run / "figures" / f"falsify_{name}.png",
                                   f"{cfg.env.id} / {name}: {f.method}, {res.evaluations} evaluations")
    write_counterexamples(run, results, space, f.exclusion_radius)
    return results


class CallablePolicy:
    """An :class:`~marlrefine.rl.networks.ActingPolicy` over ``fn(obs) -> actions`` (deterministic:
    falsification rolls out deterministically; the log-probs are zeros)."""

    def __init__(self, fn: Callable[[np.ndarray], np.ndarray], env: VecEnv):
        self.fn, self.n_agents = fn, env.n_agents
        self.action_kind = "discrete" if isinstance(env.action_space, spaces.Discrete) else "box"
        self._shape = () if self.action_kind == "discrete" else tuple(env.action_space.shape or ())

    def features(self, obs: np.ndarray) -> np.ndarray:
        return np.asarray(obs, dtype=np.float32)

    def act(self, obs: np.ndarray, deterministic: bool = True, generator: torch.Generator | None = None,
            epsilon: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
        actions = np.asarray(self.fn(np.asarray(obs)))
        want = np.shape(obs)[:2] + self._shape
        if actions.shape != want:
            raise EnvError(f"the policy returned actions of shape {actions.shape} for observations of shape "
                           f"{np.shape(obs)}; return (B, M{', A' if self._shape else ''}) = {want}")
        return actions, np.zeros(want[:2], np.float32)


def falsify(policy: Callable[[np.ndarray], np.ndarray] | Policy, env: VecEnv | Callable[[int], VecEnv],
            specs: Spec | Sequence[Spec], *, out: str | Path, method: str = "bo", budget: int = 200, batch: int = 8,
            seed: int = 0, policy_id: str | None = None, progress: bool = True, **bo_options: Any
            ) -> dict[str, CampaignResult]:
    """One resumable campaign per spec on ``env`` (a VecEnv of ``batch`` copies, or a factory
    ``make(num_envs) -> VecEnv``), stores under ``out/falsify/``, ``out/counterexamples.json``.

    ``policy_id`` names the policy in the stores' identity (default: a marlrefine policy's weight
    digest, or the callable's qualified name): a store of another policy is refused, not mixed.
    ``bo_options`` go to the BO falsifier (``candidates``, ``initial``, ``exclusion_radius``, ...).
    """
    specs = [specs] if isinstance(specs, Spec) else list(specs)
    if not specs:
        raise ValueError("falsify: give at least one Spec")
    for spec in specs:
        check_name(spec.name, "spec name")
    vec = env if isinstance(env, VecEnv) else env(batch * len(specs))  # every spec's batch in one rollout
    if not isinstance(vec, VecEnv):
        raise EnvError(f"falsify: env must be a VecEnv or a factory returning one, got {type(vec).__name__}; wrap a "
                       f"PettingZoo ParallelEnv in marlrefine.envs.pettingzoo.ParallelEnvVec")
    for spec in specs:
        spec.check_signals(list(vec.signal_shapes))
    acting: Policy | CallablePolicy
    if isinstance(policy, Policy):
        acting, policy_name = policy, policy_id or policy_fingerprint(policy)
    elif callable(policy):
        acting = CallablePolicy(policy, vec)
        policy_name = policy_id or f"callable {getattr(policy, '__module__', '?')}.{getattr(policy, '__qualname__', '?')}"
    else:
        raise TypeError(f"falsify: policy must be a callable obs -> actions or a marlrefine Policy, "
                        f"got {type(policy).__name__}")
    run = prepare_dir(out, "out")
    with DirectoryLock(run / "falsify", "falsification store"):
        write_json(run / "source.json", {"policy": policy_name, "black_box": not isinstance(policy, Policy),
                                         "env": vec.env_id, "specs": [s.name for s in specs]})
        identity = {"method": method, "seed": seed, "batch": batch, "deterministic": True, "policy": policy_name,
                    "env": {"id": vec.env_id, "space": repr(vec.param_space)}}
        campaigns = [open_campaign(spec, vec.param_space, run, identity, budget, bo_options) for spec in specs]
        results = campaigns_with_progress(campaigns, one_rollout(vec, acting), progress)
        write_counterexamples(run, results, vec.param_space, bo_options.get("exclusion_radius", 0.05))
    return results


def require_refinable(run: str | Path) -> None:
    """A one-line error when ``run``'s counterexamples came from a black-box policy."""
    source = Path(run) / "source.json"
    if source.exists() and json.loads(source.read_text()).get("black_box"):
        raise EnvError(f"'{run}' was falsified with a black-box policy; refinement changes a policy's weights, so it "
                       f"needs a marlrefine checkpoint: pass --policy DIR (train one, or import yours)")
