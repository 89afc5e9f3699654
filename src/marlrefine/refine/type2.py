"""Type-2 refinement (paper Alg. 3): from the saddle state (the state before the
first violation in the replay under π_updated), π_safe and V_safe, initialised
as copies of π_updated and V_updated, are trained by PPO with the Type-2
reward (δ near the boundary, β_t (φ_X(s') - t') when violated)."""

from __future__ import annotations

import copy
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from marlrefine.envs.base import VecEnv
from marlrefine.refine.shaping import ShapingConfig, type2_reward
from marlrefine.rl.evaluate import rollout_batches, spec_outcome
from marlrefine.rl.mappo import MAPPOTrainer, TrainConfig
from marlrefine.rl.networks import Critic, Policy
from marlrefine.rl.rollout import NominalStarts, ParamStarts, SnapshotStarts, collect_episodes, every_start
from marlrefine.specs import Spec, earliest_violation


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

    def repeated(self, k: int) -> SaddleStates:
        idx = np.tile(np.arange(len(self)), max(1, k))
        return SaddleStates(self.rows[idx], self.times[idx], {key: v[idx] for key, v in self.snapshot.items()},
                            self.params[idx], self.seeds[idx])

    def merged(self, other: SaddleStates) -> SaddleStates:
        if not len(self):
            return other
        if not len(other):
            return self
        cat = np.concatenate
        return SaddleStates(cat([self.rows, other.rows]), cat([self.times, other.times]),
                            {k: cat([v, other.snapshot[k]]) for k, v in self.snapshot.items()},
                            cat([self.params, other.params]), cat([self.seeds, other.seeds]))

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
    ep = collect_episodes(env, policy, ParamStarts(params, seeds, order="cycle"), np.random.default_rng(0),
                          deterministic=deterministic, specs=specs, snapshots=True)
    first = earliest_violation(spec_outcome(s, ep).first_violation for s in specs)
    snaps = ep.snapshots
    rows = np.flatnonzero(first >= 1)
    times = first[rows] - 1
    snapshot = {k: np.stack([snaps[t][k][b] for b, t in zip(rows, times)]) for k in snaps[0]} if len(rows) else {}
    return SaddleStates(rows, times, snapshot, params[rows], np.asarray(seeds)[rows])


@torch.no_grad()
def safe_behaviour(env: VecEnv, policy: Policy, specs: list[Spec], episodes: int, seed: int,
                   extra_params: np.ndarray | None = None, extra_seeds: np.ndarray | None = None
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """(features, actions) of ``policy`` (deterministic) for every agent along the episodes in
    which that agent violates no spec: ``episodes`` nominal ones (a finite space of at most that
    many points: each valid point once, :func:`every_start`) plus those from ``extra_params``
    (the counterexamples). Where it is already safe, π_safe is anchored to it."""
    rng = np.random.default_rng(seed)
    exact = every_start(env.param_space, episodes, rng)
    if exact is not None:  # each batch with its real rows (the last one is padded by cycling)
        parts = rollout_batches(env, policy, *exact, specs=specs)
    else:
        parts = [(collect_episodes(env, policy, NominalStarts(), rng, deterministic=True, specs=specs), slice(None))
                 for _ in range(max(1, -(-episodes // env.num_envs)))]
    if extra_params is not None and len(extra_params):
        extra_seeds = np.zeros(len(extra_params), np.int64) if extra_seeds is None else extra_seeds
        # every row of the batches, the cycled repeats too: they weight the counterexamples
        parts += [(ep, slice(None)) for ep, _ in rollout_batches(env, policy, extra_params, extra_seeds, specs=specs)]
    feats, acts = [], []
    for ep, rows in parts:
        # per agent: an agent that violates nothing in an episode is safe there, whatever the others do
        safe = np.all([ep.satisfied[s.name].all(axis=1) for s in specs], axis=0) if specs else \
            np.ones(ep.active.shape[::2], bool)
        T = ep.actions.shape[1]
        mask = ep.active[rows, :T] & safe[rows, None, :]
        feats.append(ep.features[rows, :T][mask])
        acts.append(ep.actions[rows][mask])
    return torch.as_tensor(np.concatenate(feats)), torch.as_tensor(np.concatenate(acts))


def train_type2(env: VecEnv, updated: Policy, critic: Critic, *, saddles: SaddleStates, specs: list[Spec],
                train: TrainConfig, shaping: ShapingConfig, progress: bool = True, log_path=None,
                label: str = "type-2 safe policy", anchor: tuple[torch.Tensor, torch.Tensor] | None = None,
                failures: Callable[[Policy], int] | None = None) -> tuple[Policy, Critic, MAPPOTrainer, int | None]:
    """Alg. 3: π_safe <- a copy of π_updated, trained by PPO from the saddle states with the
    Type-2 reward, its advantage from the critic given (V_safe: a copy of V_updated as in the
    paper, or a fresh one, see RefineConfig.type2_critic); anchored, if given, to π_updated's
    own actions where it was safe.

    ``failures(policy)`` (how many counterexamples a policy still fails, replayed
    deterministically, plus how many it no longer completes that π_updated completed) is checked
    every ``train.checkpoint_every`` iterations; the first
    iterate with the fewest failures is returned (stochastic training wobbles), with its
    iteration (0: the start; None without ``failures``, when the last iterate is returned).
    """
    policy, critic = copy.deepcopy(updated), copy.deepcopy(critic)
    trainer = MAPPOTrainer(env, policy, critic, train, saddles.starts(), specs, type2_reward(shaping), anchor)
    best = {"failures": failures(policy) if failures else None, "state": copy.deepcopy(policy.state_dict()),
            "critic": copy.deepcopy(critic.state_dict()), "iteration": 0}

    def keep_best(tr: MAPPOTrainer) -> None:
        n = failures(tr.policy)
        if n < best["failures"]:
            best.update(failures=n, state=copy.deepcopy(tr.policy.state_dict()),
                        critic=copy.deepcopy(tr.critic.state_dict()), iteration=len(tr.history))

    trainer.train(log_path, progress=progress, label=label, on_checkpoint=keep_best if failures else None)
    if failures is None:
        return policy, critic, trainer, None
    policy.load_state_dict(best["state"])
    critic.load_state_dict(best["critic"])
    return policy, critic, trainer, best["iteration"]
