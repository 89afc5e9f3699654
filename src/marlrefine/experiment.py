"""Training and evaluation driven by a :class:`~marlrefine.config.Config`.

Used by the CLI and by later stages (falsification, refinement) that need a
policy trained, loaded or evaluated the same way.
"""

from __future__ import annotations

import hashlib
import platform
import time
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from typing import TYPE_CHECKING

from marlrefine.config import Config, parse_config
from marlrefine.envs.base import VecEnv
from marlrefine.rl.checkpoint import load_checkpoint, save_checkpoint
from marlrefine.rl.mappo import MAPPOTrainer, read_log, write_log
from marlrefine.rl.networks import ActionSpec, Architecture, Critic, Policy
from marlrefine.rl.evaluate import Outcomes, rollout_outcomes
from marlrefine.rl.rollout import NominalStarts
from marlrefine.specs import Spec

if TYPE_CHECKING:
    from marlrefine.falsify.campaign import CampaignResult


def architecture_for(env: VecEnv, cfg: Config) -> Architecture:
    p = cfg.policy
    return Architecture(obs_dim=int(env.observation_space.shape[0]), state_dim=int(env.state_dim),
                        n_agents=env.n_agents, action=ActionSpec.from_space(env.action_space),
                        hidden=tuple(p.hidden), activation=p.activation, agent_id=p.agent_id,
                        critic=p.critic, log_std_init=p.log_std_init)


def require_specs(cfg: Config) -> None:
    """One-line error for a config without ``[[specs]]`` (falsification and refinement need one)."""
    from marlrefine.config import ConfigError

    if not cfg.specs:
        raise ConfigError(f"{cfg.source or 'the config'} has no [[specs]]; add at least one, e.g. [[specs]] "
                          f"name = \"safe\", scope = \"local\", formula = \"always(x[i] > 0)\"")


def check_trained_on(cfg: Config, directory: str | Path) -> dict:
    """The checkpoint's meta.json, after a one-line error if it was trained on another env than the config's
    (checked before anything else, so the error names the real mismatch)."""
    from marlrefine.config import ConfigError
    from marlrefine.rl.checkpoint import read_meta

    meta = read_meta(directory)
    env = meta.get("env")
    trained_on = env.get("id") if isinstance(env, dict) else None
    if trained_on and trained_on != cfg.env.id:
        raise ConfigError(f"policy '{directory}' was trained on '{trained_on}', the config is for '{cfg.env.id}'; "
                          f"use a config for '{trained_on}' or a policy trained on '{cfg.env.id}'")
    return meta


def check_policy_fits(cfg: Config, policy: Policy, name: str = "the policy", env: VecEnv | None = None) -> None:
    """One-line error when ``policy`` cannot act in the config's env (another layout, agent count, action);
    ``env`` is one already built from the config (else one copy is built)."""
    from marlrefine.config import ConfigError

    want, have = architecture_for(env if env is not None else cfg.make_env(1), cfg), policy.arch
    for key, what in (("n_agents", "agents"), ("obs_dim", "observation size"), ("action", "action space")):
        if getattr(want, key) != getattr(have, key):
            raise ConfigError(f"{name} was made for {what} {getattr(have, key)}, but the config's env "
                              f"'{cfg.env.id}' has {getattr(want, key)}; use the config it was trained with "
                              f"(its config.toml) or train a policy for this env")


def new_networks(arch: Architecture, seed: int) -> tuple[Policy, Critic]:
    """Freshly initialised actor and critic, deterministic in ``seed``."""
    torch.manual_seed(seed)
    return Policy(arch), Critic(arch)


def train_policy(cfg: Config, out: str | Path, progress: bool = True, command: str | None = None,
                 init: str | Path | None = None) -> tuple[Policy, Critic, dict]:
    """Train π_old with MAPPO from nominal starts; write the checkpoint, log, curve and config to ``out``.

    ``command`` (the command line that reproduces the run) is kept in meta.json. ``init`` continues
    from a checkpoint of the same architecture: its weights, value normaliser and training log
    (the new iterations are appended, so the log and curve cover the whole training).
    """
    out = Path(out)
    command = command or f"marlrefine train {cfg.source or 'CONFIG'} --out {out}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(cfg.to_toml())
    env = cfg.make_env()
    arch = architecture_for(env, cfg)
    earlier: list[dict] = []
    if init is not None:
        policy, critic, init_meta = load_checkpoint(init, expect=arch)
        earlier = read_log(Path(init) / "train_log.csv")
        command = f"{init_meta.get('command', '')} && {command}".lstrip(" &")
    else:
        policy, critic = new_networks(arch, cfg.train.seed)
    trainer = MAPPOTrainer(env, policy, critic, cfg.train, NominalStarts())
    t0 = time.perf_counter()
    steps0 = int(earlier[-1]["env_steps"]) if earlier else 0

    def meta() -> dict:
        last = trainer.history[-1] if trainer.history else {}
        return {"env": {"id": cfg.env.id, "options": cfg.env.options}, "config": cfg.to_dict(), "command": command,
                "steps": steps0 + trainer.env_steps, "iterations": len(earlier) + len(trainer.history),
                "mean_return": last.get("mean_return"), "success_rate": last.get("success_rate"),
                "train_seconds": round(time.perf_counter() - t0, 2), "torch": torch.__version__,
                "python": platform.python_version()}

    log = out / ("train_log.csv" if init is None else "train_log_continued.csv")
    def checkpoint(_trainer) -> None:  # returns None: a checkpoint never stops training
        save_checkpoint(out, policy, critic, meta())

    history = trainer.train(log, progress=progress, label=f"train {cfg.env.id}", on_checkpoint=checkpoint)
    if not history:  # iterations = 0: still leave a loadable checkpoint
        save_checkpoint(out, policy, critic, meta())
    if earlier:  # one log for the whole training: the earlier rows, then these with offsets
        k0 = int(earlier[-1]["iteration"])
        history = earlier + [{**row, "iteration": k0 + row["iteration"], "env_steps": steps0 + row["env_steps"]}
                             for row in history]
        write_log(out / "train_log.csv", history)
        log.unlink(missing_ok=True)
    if history:
        from marlrefine.report.plots import plot_learning_curve
        plot_learning_curve(history, out / "learning_curve.png", f"MAPPO on {cfg.env.id}")
    return policy, critic, meta()


def load_policy(directory: str | Path) -> tuple[Policy, Critic, Config, dict]:
    """A checkpoint with the config it was trained with (for env and specs)."""
    from marlrefine.rl.checkpoint import read_meta

    meta = read_meta(directory)
    cfg = parse_config(meta["config"], f"{directory}/meta.json")
    env = cfg.make_env(1)
    policy, critic, meta = load_checkpoint(directory, expect=architecture_for(env, cfg))
    return policy, critic, cfg, meta


def evaluate_policy(cfg: Config, policy: Policy, params: np.ndarray | None = None, episodes: int = 100,
                    seed: int = 0, deterministic: bool = True, specs: Sequence[Spec] | None = None,
                    batch: int | None = None) -> Outcomes:
    """Roll ``policy`` out from ``params`` (or ``episodes`` nominal draws with ``seed``)."""
    specs = cfg.build_specs() if specs is None else list(specs)
    probe = cfg.make_env(1)
    rng = np.random.default_rng(seed)
    if params is None:
        params = probe.param_space.sample(episodes, rng)
        seeds = rng.integers(0, 2**31 - 1, size=len(params))
    else:
        params = probe.param_space.check_shape(params)
        seeds = np.arange(len(params), dtype=np.int64) + seed
    env = cfg.make_env(min(batch or cfg.train.num_envs, len(params)))
    return rollout_outcomes(env, policy, specs, params, seeds, deterministic,
                            torch.Generator().manual_seed(seed))


def policy_fingerprint(policy: Policy) -> str:
    """A short hash of the actor's weights (ties a falsification store to its policy)."""
    h = hashlib.sha256()
    for k, v in sorted(policy.state_dict().items()):
        h.update(k.encode())
        h.update(v.detach().cpu().numpy().tobytes())
    return h.hexdigest()[:16]


def falsify_policy(cfg: Config, policy: Policy, run: str | Path, spec_names: Sequence[str] | None = None,
                   progress: bool = True, plots: bool = True) -> dict[str, "CampaignResult"]:
    """One resumable campaign per spec (cfg.falsify, on the backend of cfg.parallel), stores under
    ``run/falsify/``, ``counterexamples.json`` and the Fig. 4 plots under ``run/figures/``."""
    from marlrefine.rundir import DirectoryLock, check_name, prepare_dir

    run = prepare_dir(run)
    require_specs(cfg)
    specs = cfg.build_specs() if not spec_names else [cfg.spec(n) for n in spec_names]
    for spec in specs:
        check_name(spec.name, "spec name")
    with DirectoryLock(run / "falsify", "falsification store"):
        return _falsify_locked(cfg, policy, run, specs, progress, plots)


def _falsify_locked(cfg: Config, policy: Policy, run: Path, specs: list[Spec], progress: bool,
                    plots: bool) -> dict[str, "CampaignResult"]:
    from marlrefine.falsify import make_falsifier
    from marlrefine.falsify.campaign import run_campaign, write_counterexamples
    from marlrefine.falsify.store import EvaluationStore
    from marlrefine.parallel import LocalEvaluator, RayEvaluator, ensure_ray, single_process_env
    from marlrefine.progress import progress_bar
    from marlrefine.report.plots import plot_falsification

    f = cfg.falsify
    local = cfg.parallel.backend == "local"
    env = cfg.make_env(f.batch) if local else single_process_env(cfg, 1)  # ray: the actors hold the envs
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
            identity = {"spec": spec.name, "scope": spec.scope, "formula": spec.formula, "method": f.method,
                        "seed": f.seed, "batch": f.batch, "deterministic": f.deterministic, "policy": fingerprint,
                        "env": {"id": cfg.env.id, **cfg.env.options},
                        **({"bo": f.bo_options()} if f.method == "bo" else {})}
            store = EvaluationStore(run / "falsify" / f"{spec.name}.jsonl", identity)
            falsifier = make_falsifier(f.method, env.param_space, f.seed, **(f.bo_options() if f.method == "bo" else {}))
            with progress_bar(f"falsify {spec.name} ({f.method})", total=f.budget, enabled=progress) as bar:
                done = [0]

                def on_batch(res, bar=bar, done=done):
                    bar.advance(f"counterexamples {len(res.violations)}  lowest {res.lowest_robustness:.3g}",
                                n=res.evaluations - done[0])
                    done[0] = res.evaluations

                results[spec.name] = run_campaign(evaluator.with_spec(spec), falsifier, store, f.budget, f.batch,
                                                  f.seed, on_batch)
            if plots and results[spec.name].records:
                plot_falsification(results[spec.name].records, param, run / "figures" / f"falsify_{spec.name}.png",
                                   f"{cfg.env.id} / {spec.name}: {f.method}, {results[spec.name].evaluations} evaluations")
    finally:
        evaluator.close()
    write_counterexamples(run, results, env.param_space, f.exclusion_radius)
    return results
