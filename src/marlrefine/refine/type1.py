"""Type-1 refinement (paper Alg. 1 and 2).

Alg. 1: a sub-policy π_sub and critic V_sub, freshly initialised, are trained
by PPO on episodes started from the counterexamples' initial conditions with
the Type-1 reward r + β_t (φ_X(s') - t').

Alg. 2: π_old is updated by the clipped surrogate with ratio
π_old(a|s) / π_sub(a|s) (Eq. 4) times the advantage from V_sub, on π_sub's
actions, keeping only the samples whose advantage is positive (``gate =
"sample"``) or the whole trajectories of an agent whose advantage from its start,
return minus V_sub(s_0), is positive (``gate = "trajectory"``: the paper's "the
advantage of taking all actions a_l in π_sub for failure trajectory ξ_fl is
positive"); V_old is regressed to the returns. Policy B (the single-agent method)
is the same update with the advantage fixed to 1 on every sample.
"""

from __future__ import annotations

import copy
import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from marlrefine.envs.base import VecEnv
from marlrefine.refine.shaping import ShapingConfig, type1_reward
from marlrefine.rl.mappo import MAPPOTrainer, TrainConfig, concat_samples, episodes_to_samples
from marlrefine.rl.networks import Critic, Policy
from marlrefine.rl.ppo import PPOConfig, make_optimizer, ppo_update
from marlrefine.rl.rollout import Episodes, ParamStarts, collect_episodes, gae
from marlrefine.specs import Spec

# Alg. 2's gates, the default first: "trajectory" (an agent's whole trajectory whose return from s_0
# beats V_sub(s_0), the paper's wording; by measurement on CACC, docs/departures.md) or "sample"
# (every sample with a positive advantage from V_sub, earlier releases)
GATES = ("trajectory", "sample")


@dataclass
class UpdateStats:
    rounds: int
    env_steps: int
    samples: int
    positive: int


def train_sub_policy(env: VecEnv, policy: Policy, critic: Critic, *, specs: list[Spec], params: np.ndarray,
                     seeds: np.ndarray, train: TrainConfig, shaping: ShapingConfig, progress: bool = True,
                     log_path: str | Path | None = None, label: str = "type-1 sub-policy",
                     converged: Callable[[Policy], np.ndarray] | None = None, jitter: float = 0.0,
                     std_floor: float = 0.0) -> MAPPOTrainer:
    """Alg. 1: train π_sub, V_sub in place from the counterexample starts.

    Args:
        env: the copies to train in.
        policy, critic: π_sub and V_sub (fresh, or copies of π_old), trained in place.
        specs: the specs whose combined robustness φ_X shapes the reward (Eq. 3).
        params, seeds: (n, P) counterexample starts and (n,) their episode seeds.
        train: iterations, copies and PPO settings; ``train.checkpoint_every`` paces ``converged``.
        shaping: β and the penalty (:class:`ShapingConfig`).
        converged: called on π_sub every ``train.checkpoint_every`` iterations, the rows of ``params``
            it still fails: none stops training, else half of the next starts come from them.
        jitter: also start from the counterexamples' neighbourhood (see :class:`ParamStarts`).
        std_floor: a box policy explores with an action std of at least this fraction of each
            action's range while it trains, and gets its own std back after (0: as it is).
    """
    starts = ParamStarts(params, seeds, order="random", jitter=jitter)
    own_log_std = widen_exploration(policy, std_floor)
    trainer = MAPPOTrainer(env, policy, critic, train, starts, specs, type1_reward(shaping))

    def check(tr: MAPPOTrainer) -> bool:
        assert converged is not None
        starts.focus = converged(tr.policy)
        return not len(starts.focus)

    trainer.train(log_path, progress=progress, label=label, on_checkpoint=None if converged is None else check)
    if own_log_std is not None:
        with torch.no_grad():
            policy.log_std.copy_(own_log_std)
    return trainer


def widen_exploration(policy: Policy, fraction: float) -> torch.Tensor | None:
    """Raise a box policy's action std to at least ``fraction`` of each action's range, in place;
    the log std it had (None when nothing changes). A converged policy's std is a small share of
    its range (CACC's π_old: 0.066 m/s² of a 5 m/s² range), and PPO's clipped ratio then lets
    its mean move about that much per update."""
    if fraction <= 0 or policy.action_kind != "box":
        return None
    own = policy.log_std.detach().clone()
    action = policy.arch.action
    floor = torch.log(fraction * torch.as_tensor(np.subtract(action.high, action.low), dtype=own.dtype))
    with torch.no_grad():
        policy.log_std.copy_(torch.maximum(own, floor))
    return own


@dataclass(frozen=True)
class PolicyUpdate:
    """Settings of one Alg. 2 update.

    ``advantage="sub"`` (ours: V_sub's GAE, positive samples only) or ``"one"`` (Policy B, the
    single-agent method: every sample, advantage 1); ``rounds`` x ``rollouts`` batches of π_sub
    episodes; ``gamma``/``lam`` for V_sub's GAE; ``seed`` for the rollouts and minibatches;
    ``jitter`` as in Alg. 1.
    """

    ppo: PPOConfig
    shaping: ShapingConfig
    rounds: int
    rollouts: int
    gamma: float
    lam: float
    seed: int
    advantage: str = "sub"
    jitter: float = 0.0
    gate: str = GATES[0]  # with advantage "sub": keep whole positive trajectories, or positive samples

    def __post_init__(self) -> None:
        if self.advantage not in ("sub", "one"):
            raise ValueError("advantage must be 'sub' (from V_sub, positive only) or 'one' (Policy B)")
        if self.gate not in GATES:
            raise ValueError(f"gate must be {' or '.join(map(repr, GATES))}, got '{self.gate}'")


def trajectory_advantage(ep: Episodes, gamma: float) -> np.ndarray:
    """(B,M) each agent's advantage over its whole trajectory: the discounted return from s_0
    (bootstrapped where the horizon cut it) minus V(s_0), i.e. GAE with λ = 1 at t = 0."""
    return gae(ep, gamma, 1.0)[0][:, 0]


def trajectory_gate(ep: Episodes, gamma: float) -> torch.Tensor:
    """Per flat sample (the order of :func:`episodes_to_samples`): True where the sample's
    trajectory, for its agent, has a positive :func:`trajectory_advantage`."""
    T = ep.actions.shape[1]
    keep = np.broadcast_to((trajectory_advantage(ep, gamma) > 0)[:, None, :], ep.active[:, :T].shape)
    return torch.as_tensor(keep[ep.active[:, :T]])


def update_policy(env: VecEnv, old: Policy, old_critic: Critic, sub: Policy, sub_critic: Critic, *,
                  specs: list[Spec], params: np.ndarray, seeds: np.ndarray, settings: PolicyUpdate,
                  anchor: tuple[torch.Tensor, torch.Tensor] | None = None,
                  converged: Callable[[Policy], bool] | None = None) -> tuple[Policy, Critic, UpdateStats]:
    """Alg. 2 on copies of π_old, V_old: the clipped surrogate with ratio π_old/π_sub (Eq. 4) on
    π_sub's actions from the counterexample starts ``params``/``seeds``; V_old regressed to the
    returns. ``anchor`` (state features, actions) of π_old where it is safe, weighted by
    ``settings.ppo.anchor_coef``, keeps the update from moving π_old elsewhere (the minimal change).
    ``converged``, called on the updated policy after each round, stops the update when True: the
    fewest rounds that fix the counterexamples, the smallest change."""
    s = settings
    policy, critic = copy.deepcopy(old), copy.deepcopy(old_critic)
    ppo = dataclasses.replace(s.ppo, normalize_advantage=False)  # all kept advantages are > 0: keep their sign
    optimizer = make_optimizer(policy, critic, ppo.lr)
    rng = np.random.default_rng(s.seed)
    gen = torch.Generator().manual_seed(s.seed)
    start = ParamStarts(params, seeds, order="random", jitter=s.jitter)
    steps = n_samples = n_positive = rounds = 0
    for rounds in range(1, s.rounds + 1):  # noqa: B007 - the rounds run are reported
        batches = [collect_episodes(env, sub, start, rng, gen, critic=sub_critic, specs=specs,
                                    reward_shaping=type1_reward(s.shaping)) for _ in range(s.rollouts)]
        steps += sum(ep.num_steps for ep in batches)
        parts = [episodes_to_samples(ep, s.gamma, s.lam, sub_critic) for ep in batches]
        n_samples += sum(len(p) for p in parts)
        if s.advantage == "sub" and s.gate == "trajectory":
            samples = concat_samples([p.select(trajectory_gate(ep, s.gamma)) for p, ep in zip(parts, batches)])
        elif s.advantage == "sub":
            samples = concat_samples(parts)
            samples = samples.select(samples.advantages > 0)
        else:
            samples = concat_samples(parts)
            samples.advantages = torch.ones_like(samples.advantages)
        n_positive += len(samples)
        policy.train()
        critic.train()
        ppo_update(policy, critic, optimizer, samples, ppo, gen, n_agents=env.n_agents, anchor=anchor)
        policy.eval()
        critic.eval()
        if converged is not None and converged(policy):
            break
    return policy, critic, UpdateStats(rounds, steps, n_samples, n_positive)
