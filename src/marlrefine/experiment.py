"""Training, loading and evaluation driven by a :class:`~marlrefine.config.Config`, and the
checks that a policy fits a config.

Used by the CLI and by later stages (falsification, refinement) that need a policy trained,
loaded or evaluated the same way. Falsifying a policy is :mod:`marlrefine.falsification`.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import Config, parse_config
from marlrefine.envs.base import VecEnv
from marlrefine.rl.checkpoint import load_checkpoint, save_checkpoint
from marlrefine.rl.evaluate import Outcomes, rollout_outcomes
from marlrefine.rl.mappo import MAPPOTrainer, read_log, write_log
from marlrefine.rl.networks import ActionSpec, Architecture, Critic, Policy
from marlrefine.rl.rollout import NominalStarts, nominal_draws
from marlrefine.specs import Spec


def architecture_for(env: VecEnv, cfg: Config) -> Architecture:
    p = cfg.policy
    return Architecture(obs_dim=int((env.observation_space.shape or (0,))[0]), state_dim=int(env.state_dim),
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

    want, have = architecture_for(env if env is not None else cfg.probe_env, cfg), policy.arch
    for key, what in (("n_agents", "agents"), ("obs_dim", "observation size"), ("action", "action space")):
        if getattr(want, key) != getattr(have, key):
            raise ConfigError(f"{name} was made for {what} {getattr(have, key)}, but the config's env "
                              f"'{cfg.env.id}' has {getattr(want, key)}; use the config it was trained with "
                              f"(its config.toml) or train a policy for this env")


def new_networks(arch: Architecture, seed: int) -> tuple[Policy, Critic]:
    """Freshly initialised actor and critic, deterministic in ``seed`` (torch's global generator
    is seeded for the initialisation and restored afterwards)."""
    with torch.random.fork_rng():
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
    env = env_from(cfg)
    arch = architecture_for(env, cfg)
    earlier: list[dict] = []
    if init is not None:
        policy, critic, init_meta = load_checkpoint(init, expect=arch)
        earlier = read_log(Path(init) / "train_log.csv")
        command = f"{init_meta.get('command', '')} && {command}".lstrip(" &")
    else:
        policy, critic = new_networks(arch, cfg.train.seed)
    # the specs only measure (their violation rates go to TensorBoard when it is installed); no shaping
    starts = NominalStarts(env.param_space.narrowed(cfg.train.start_box) if cfg.train.start_box else None)
    trainer = MAPPOTrainer(env, policy, critic, cfg.train, starts, specs_from(cfg))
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
    policy, critic, meta = load_checkpoint(directory, expect=architecture_for(cfg.probe_env, cfg))
    return policy, critic, cfg, meta


def evaluate_policy(cfg: Config, policy: Policy, params: np.ndarray | None = None, episodes: int = 100,
                    seed: int = 0, deterministic: bool = True, specs: Sequence[Spec] | None = None,
                    batch: int | None = None) -> Outcomes:
    """Roll ``policy`` out from ``params`` (or ``episodes`` nominal draws with ``seed``)."""
    specs = specs_from(cfg) if specs is None else list(specs)
    probe = cfg.probe_env
    rng = np.random.default_rng(seed)
    if params is None:
        params, seeds = nominal_draws(probe.param_space, episodes, rng)
    else:
        params = probe.param_space.check_shape(params)
        seeds = np.arange(len(params), dtype=np.int64) + seed
    env = env_from(cfg, min(batch or cfg.train.num_envs, len(params)))
    return rollout_outcomes(env, policy, specs, params, seeds, deterministic,
                            torch.Generator().manual_seed(seed))
