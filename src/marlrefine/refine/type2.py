"""Type-2 refinement (paper Alg. 3): from the saddle state (the state before the
first violation in the replay under π_updated), π_safe and V_safe, initialised
as copies of π_updated and V_updated, are trained by PPO with the Type-2
reward (δ near the boundary, β_t (φ_X(s') - t') when violated)."""

from __future__ import annotations

import copy
from dataclasses import dataclass

import numpy as np
import torch

from marlrefine.envs.base import VecEnv
from marlrefine.refine.shaping import ShapingConfig, type2_reward
from marlrefine.rl.mappo import MAPPOTrainer, TrainConfig
from marlrefine.rl.networks import Critic, Policy
from marlrefine.rl.rollout import ParamStarts, SnapshotStarts
from marlrefine.specs import Spec


@dataclass
class SaddleStates:
    """Batched snapshot of the saddle states of ``rows`` of the counterexample list."""

    rows: np.ndarray  # indices into the counterexamples
    times: np.ndarray  # step of the saddle state (first violation - 1)
    snapshot: dict
    params: np.ndarray
    seeds: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)

    def starts(self) -> SnapshotStarts:
        """A start provider drawing saddle states at random for every copy."""
        return SnapshotStarts(self.snapshot, self.params, self.seeds, order="random")


@torch.no_grad()
def find_saddle_states(make_env, policy: Policy, specs: list[Spec], params: np.ndarray, seeds: np.ndarray,
                       deterministic: bool = True) -> SaddleStates:
    """Replay every counterexample under ``policy`` with a snapshot per step; the saddle
    state of one that fails at step k >= 1 is its snapshot at k - 1. Those that no longer
    fail, or fail at the initial state (irrecoverable), have none."""
    params = np.asarray(params, float)
    env: VecEnv = make_env(len(params))
    obs, _, _ = ParamStarts(params, seeds, order="cycle")(env, np.random.default_rng(0))
    snaps, sig = [env.snapshot()], [env.signals()]
    done = np.zeros(len(params), dtype=bool)
    lengths = np.zeros(len(params), dtype=np.int64)
    for _ in range(env.horizon):
        actions, _ = policy.act(obs, deterministic=deterministic)
        obs, _, step_done, _ = env.step(actions)
        lengths += ~done
        done |= step_done
        snaps.append(env.snapshot())
        sig.append(env.signals())
        if done.all():
            break
    signals = {k: np.stack([s[k] for s in sig], 1) for k in sig[0]}
    first = np.full(len(params), -1)
    for spec in specs:
        f = spec.first_violation(signals, lengths + 1)
        first = np.where((f >= 0) & ((first < 0) | (f < first)), f, first)
    rows = np.flatnonzero(first >= 1)
    times = first[rows] - 1
    snapshot = {k: np.stack([snaps[t][k][b] for b, t in zip(rows, times)]) for k in snaps[0]} if len(rows) else {}
    return SaddleStates(rows, times, snapshot, params[rows], np.asarray(seeds)[rows])


def train_type2(env: VecEnv, updated: Policy, updated_critic: Critic, saddles: SaddleStates, specs: list[Spec],
                train: TrainConfig, shaping: ShapingConfig, progress: bool = True, log_path=None,
                label: str = "type-2 safe policy") -> tuple[Policy, Critic, MAPPOTrainer]:
    """Alg. 3: π_safe, V_safe <- copies of π_updated, V_updated; PPO from the saddle states."""
    policy, critic = copy.deepcopy(updated), copy.deepcopy(updated_critic)
    trainer = MAPPOTrainer(env, policy, critic, train, saddles.starts(), specs, type2_reward(shaping))
    trainer.train(log_path, progress=progress, label=label)
    return policy, critic, trainer
