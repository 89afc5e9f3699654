"""Training and evaluation driven by a :class:`~marlrefine.config.Config`.

Used by the CLI and by later stages (falsification, refinement) that need a
policy trained, loaded or evaluated the same way.
"""

from __future__ import annotations

import platform
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from marlrefine.config import Config, parse_config
from marlrefine.envs.base import VecEnv
from marlrefine.rl.checkpoint import load_checkpoint, save_checkpoint
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.networks import ActionSpec, Architecture, Critic, Policy
from marlrefine.rl.rollout import NominalStarts, ParamStarts, collect_episodes
from marlrefine.specs import Spec


def architecture_for(env: VecEnv, cfg: Config) -> Architecture:
    p = cfg.policy
    return Architecture(obs_dim=int(env.observation_space.shape[0]), state_dim=int(env.state_dim),
                        n_agents=env.n_agents, action=ActionSpec.from_space(env.action_space),
                        hidden=tuple(p.hidden), activation=p.activation, agent_id=p.agent_id,
                        critic=p.critic, log_std_init=p.log_std_init)


def new_networks(arch: Architecture, seed: int) -> tuple[Policy, Critic]:
    """Freshly initialised actor and critic, deterministic in ``seed``."""
    torch.manual_seed(seed)
    return Policy(arch), Critic(arch)


def train_policy(cfg: Config, out: str | Path, progress: bool = True,
                 command: str | None = None) -> tuple[Policy, Critic, dict]:
    """Train π_old with MAPPO from nominal starts; write the checkpoint, log, curve and config to ``out``.

    ``command`` (the command line that reproduces the run) is kept in meta.json.
    """
    out = Path(out)
    command = command or f"marlrefine train {cfg.source or 'CONFIG'} --out {out}"
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.toml").write_text(cfg.to_toml())
    env = cfg.make_env()
    arch = architecture_for(env, cfg)
    policy, critic = new_networks(arch, cfg.train.seed)
    trainer = MAPPOTrainer(env, policy, critic, cfg.train, NominalStarts())
    t0 = time.perf_counter()

    def meta() -> dict:
        last = trainer.history[-1] if trainer.history else {}
        return {"env": {"id": cfg.env.id, "options": cfg.env.options}, "config": cfg.to_dict(), "command": command,
                "steps": trainer.env_steps, "iterations": len(trainer.history),
                "mean_return": last.get("mean_return"), "success_rate": last.get("success_rate"),
                "train_seconds": round(time.perf_counter() - t0, 2), "torch": torch.__version__,
                "python": platform.python_version()}

    history = trainer.train(out / "train_log.csv", progress=progress, label=f"train {cfg.env.id}",
                            on_checkpoint=lambda tr: save_checkpoint(out, policy, critic, meta()))
    if not history:  # iterations = 0: still leave a loadable checkpoint
        save_checkpoint(out, policy, critic, meta())
    else:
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


@dataclass
class Evaluation:
    """Per-episode outcomes of a policy from given initial parameters."""

    params: np.ndarray  # (n,P)
    seeds: np.ndarray  # (n,)
    returns: np.ndarray  # (n,) team return
    lengths: np.ndarray
    success: np.ndarray  # (n,) bool
    robustness: dict[str, np.ndarray]  # spec -> (n,)
    violated: dict[str, np.ndarray]  # spec -> (n,) bool
    first_violation: dict[str, np.ndarray]  # spec -> (n,) step or -1


def evaluate_policy(cfg: Config, policy: Policy, params: np.ndarray | None = None, episodes: int = 100,
                    seed: int = 0, deterministic: bool = True, specs: Sequence[Spec] | None = None,
                    batch: int | None = None) -> Evaluation:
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
    n = len(params)
    B = min(batch or cfg.train.num_envs, n)
    env = cfg.make_env(B)
    start = ParamStarts(params, seeds, order="cycle")
    parts: dict[str, list] = {"returns": [], "lengths": [], "success": []}
    rob = {s.name: [] for s in specs}
    sat = {s.name: [] for s in specs}
    first = {s.name: [] for s in specs}
    gen = torch.Generator().manual_seed(seed)
    for lo in range(0, n, B):
        ep = collect_episodes(env, policy, start, rng, gen, deterministic=deterministic, specs=specs)
        keep = slice(0, min(B, n - lo))
        parts["returns"].append(ep.returns()[keep])
        parts["lengths"].append(ep.lengths[keep])
        parts["success"].append(ep.success[keep])
        for s in specs:
            rob[s.name].append(ep.robustness[s.name].min(axis=(1, 2))[keep])
            ok_t = ep.satisfied[s.name].all(axis=2)
            sat[s.name].append(ok_t.all(axis=1)[keep])
            first[s.name].append(np.where(ok_t.all(axis=1), -1, (~ok_t).argmax(axis=1))[keep])
    cat = np.concatenate
    return Evaluation(params, seeds, cat(parts["returns"]), cat(parts["lengths"]), cat(parts["success"]),
                      {k: cat(v) for k, v in rob.items()}, {k: ~cat(v) for k, v in sat.items()},
                      {k: cat(v) for k, v in first.items()})

