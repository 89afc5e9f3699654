"""Batched episode collection with the two hooks later stages need.

* a **start-state provider** decides how the B copies begin: nominal random
  parameters (:class:`NominalStarts`), given parameters and seeds
  (:class:`ParamStarts`: counterexamples) or a snapshot (:class:`SnapshotStarts`:
  saddle states);
* a **reward-shaping callback** receives the finished :class:`Episodes`,
  whose ``robustness`` holds every spec's per-step, per-agent robustness
  (B,T+1,M), and returns the rewards (B,T,M) to learn from.

Episodes run until every copy is done (or the horizon), so the spec sees
whole traces. Arrays are (batch, time, agents, ...).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, Protocol, Sequence

import numpy as np
import torch

from marlrefine.envs.base import VecEnv
from marlrefine.rl.networks import Critic, Policy
from marlrefine.specs import Spec


class StartProvider(Protocol):
    def __call__(self, env: VecEnv, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Reset/restore ``env``; return obs (B,M,O), params (B,P) and seeds (B,)."""


def pick_rows(provider, n: int, k: int, rng: np.random.Generator) -> np.ndarray:
    """k of n rows: in order from ``provider._next`` (``order="cycle"``, which it advances) or at random."""
    if provider.order == "cycle":
        rows = (provider._next + np.arange(k)) % n
        provider._next = (provider._next + k) % n
        return rows
    return rng.integers(0, n, size=k)


@dataclass
class NominalStarts:
    """Uncertain parameters drawn from the env's ParamSpace, one seed per copy."""

    def __call__(self, env, rng):
        seeds = rng.integers(0, 2**31 - 1, size=env.num_envs)
        params = env.param_space.sample(env.num_envs, rng)
        return env.reset(seed=seeds.tolist(), params=params), params, seeds


@dataclass
class ParamStarts:
    """Given parameter rows (and seeds), e.g. counterexamples; B rows drawn per call.

    ``order="cycle"`` walks the rows in order (evaluation, exhaustive checks);
    ``"random"`` draws rows uniformly with the rollout rng (training). ``jitter > 0`` moves
    half of the drawn rows by up to that fraction of each parameter's range (uniform, kept
    valid): training on the neighbourhood of each counterexample, not just the point.
    """

    params: np.ndarray
    seeds: np.ndarray | None = None
    order: str = "random"
    jitter: float = 0.0
    _next: int = field(default=0, repr=False)

    def __post_init__(self):
        self.params = np.atleast_2d(np.asarray(self.params, dtype=np.float64))
        if self.seeds is None:
            self.seeds = np.zeros(len(self.params), dtype=np.int64)
        self.seeds = np.asarray(self.seeds, dtype=np.int64).reshape(-1)
        if len(self.seeds) != len(self.params):
            raise ValueError(f"ParamStarts: {len(self.params)} parameter rows but {len(self.seeds)} seeds")

    def __call__(self, env, rng):
        rows = pick_rows(self, len(self.params), env.num_envs, rng)
        params, seeds = self.params[rows], self.seeds[rows]
        if self.jitter > 0:
            space = env.param_space
            noise = rng.uniform(-1.0, 1.0, params.shape) * self.jitter * (space.high - space.low)
            moved = space.clip(params + noise)
            keep = (rng.random(len(params)) < 0.5) & space.valid(moved)
            params = np.where(keep[:, None], moved, params)
        return env.reset(seed=seeds.tolist(), params=params), params, seeds


@dataclass
class MixedStarts:
    """Each copy starts from one of ``params`` with probability ``fraction``, else nominally
    (Policy A: nominal plus counterexample starts)."""

    params: np.ndarray
    seeds: np.ndarray
    fraction: float = 0.5

    def __call__(self, env, rng):
        nominal = env.param_space.sample(env.num_envs, rng)
        pick = rng.random(env.num_envs) < self.fraction
        rows = rng.integers(0, len(self.params), size=env.num_envs)
        params = np.where(pick[:, None], np.asarray(self.params, float)[rows], nominal)
        seeds = np.where(pick, np.asarray(self.seeds)[rows], rng.integers(0, 2**31 - 1, size=env.num_envs))
        return env.reset(seed=seeds.tolist(), params=params), params, seeds


@dataclass
class SnapshotStarts:
    """Start every copy from one row of a batched snapshot of N states (saddle
    states, Alg. 3); B rows are drawn per call (``"random"``) or walked in order (``"cycle"``)."""

    snapshot: dict
    params: np.ndarray
    seeds: np.ndarray
    order: str = "random"
    _next: int = field(default=0, repr=False)

    def __call__(self, env, rng):
        rows = pick_rows(self, len(self.params), env.num_envs, rng)
        return env.restore({k: v[rows] for k, v in self.snapshot.items()}), self.params[rows], self.seeds[rows]


@dataclass
class Episodes:
    """B episodes of up to T steps. Step t is valid where ``t < lengths[b]``."""

    obs: np.ndarray  # (B,T+1,M,O) observations, the last one after the final step
    features: np.ndarray  # (B,T+1,M,D) actor inputs
    states: np.ndarray  # (B,T+1,S)
    actions: np.ndarray  # (B,T,M[,A])
    log_probs: np.ndarray  # (B,T,M) behaviour log-probs of the actions
    env_rewards: np.ndarray  # (B,T,M) as the env gave them
    rewards: np.ndarray  # (B,T,M) after shaping
    active: np.ndarray  # (B,T+1,M) agent acts at step t
    lengths: np.ndarray  # (B,) steps lived
    success: np.ndarray  # (B,) task completed
    truncated: np.ndarray  # (B,) ended by the horizon
    signals: dict[str, np.ndarray]  # name -> (B,T+1,...) from s_0 to s_T
    params: np.ndarray  # (B,P)
    seeds: np.ndarray  # (B,)
    robustness: dict[str, np.ndarray] = field(default_factory=dict)  # spec -> (B,T+1,M)
    satisfied: dict[str, np.ndarray] = field(default_factory=dict)  # spec -> (B,T+1,M) bool
    values: np.ndarray | None = None  # (B,T+1,M)
    snapshots: list[dict] | None = None  # env.snapshot() of s_0 .. s_T, when asked for

    @property
    def num_steps(self) -> int:
        return int(self.lengths.sum())

    def returns(self, shaped: bool = False) -> np.ndarray:
        """(B,) team return: rewards summed over steps and agents."""
        r = self.rewards if shaped else self.env_rewards
        return r.sum(axis=(1, 2))


RewardShaping = Callable[[Episodes], np.ndarray]


@torch.no_grad()
def collect_episodes(env: VecEnv, policy: Policy, start: StartProvider, rng: np.random.Generator,
                     generator: torch.Generator | None = None, deterministic: bool = False,
                     critic: Critic | None = None, specs: Sequence[Spec] = (),
                     reward_shaping: RewardShaping | None = None, epsilon: float = 0.0,
                     epsilon_steps: int = 0, snapshots: bool = False) -> Episodes:
    """Roll out B episodes in lock-step until all are done (at most ``env.horizon`` steps).

    ``epsilon`` > 0 explores: each agent acts uniformly at random with probability ε, in
    the first ``epsilon_steps`` steps of the episode only when that is > 0 (Type-2 explores
    the decision at the saddle state, then follows the policy). ``snapshots`` keeps
    ``env.snapshot()`` of every state (saddle-state search).
    """
    B, M = env.num_envs, env.n_agents
    obs, params, seeds = start(env, rng)
    obs_l, state_l, act_l, logp_l, rew_l, active_l = [obs], [env.state()], [], [], [], [env.active()]
    sig_l = [env.signals()]
    snap_l = [env.snapshot()] if snapshots else None
    lengths = np.zeros(B, dtype=np.int64)
    done = np.zeros(B, dtype=bool)
    success = np.zeros(B, dtype=bool)
    truncated = np.zeros(B, dtype=bool)
    for t in range(env.horizon):
        eps = epsilon if (epsilon_steps <= 0 or t < epsilon_steps) else 0.0
        actions, logp = policy.act(obs, deterministic=deterministic, generator=generator, epsilon=eps)
        obs, reward, step_done, info = env.step(actions.astype(np.int64) if policy.arch.action.kind == "discrete" else actions)
        live = ~done
        lengths += live
        newly = step_done & live
        success = np.where(newly, info["success"], success)
        truncated = np.where(newly, info["truncated"], truncated)
        done = done | step_done
        obs_l.append(obs)
        state_l.append(env.state())
        act_l.append(actions)
        logp_l.append(np.where(live[:, None], logp, 0.0))
        rew_l.append(np.where(live[:, None], reward, 0.0))
        active_l.append(env.active())
        sig_l.append(env.signals())
        if snapshots:
            snap_l.append(env.snapshot())
        if done.all():
            break
    obs_a = np.stack(obs_l, 1)
    T = len(act_l)
    alive = np.arange(T + 1)[None, :] < lengths[:, None]  # acting steps 0..len-1
    active = np.stack(active_l, 1) & alive[..., None]
    signals = {k: np.stack([s[k] for s in sig_l], 1) for k in sig_l[0]}
    ep = Episodes(
        obs=obs_a, features=policy.features(obs_a), states=np.stack(state_l, 1),
        actions=np.stack(act_l, 1), log_probs=np.stack(logp_l, 1).astype(np.float32),
        env_rewards=np.stack(rew_l, 1), rewards=np.stack(rew_l, 1), active=active, lengths=lengths,
        success=success, truncated=truncated, signals=signals, params=params, seeds=np.asarray(seeds),
        snapshots=snap_l,
    )
    for spec in specs:
        ep.robustness[spec.name] = spec.agent_robustness(signals, lengths + 1, n_agents=M)
        ep.satisfied[spec.name] = spec.agent_satisfied(signals, lengths + 1, n_agents=M)
    if reward_shaping is not None:
        shaped = np.asarray(reward_shaping(ep), dtype=np.float64)
        if shaped.shape != ep.env_rewards.shape:
            raise ValueError(f"reward_shaping returned shape {shaped.shape}, expected {ep.env_rewards.shape}")
        ep.rewards = np.where(active[:, :T], shaped, 0.0)
    if critic is not None:
        cf = critic.features(ep.states, ep.obs, ep.features)
        ep.values = critic(torch.as_tensor(cf)).numpy()
    return ep


def gae(ep: Episodes, gamma: float, lam: float) -> tuple[np.ndarray, np.ndarray]:
    """GAE(λ) advantages and returns (B,T,M) per agent.

    An agent's trace continues while it stays active; when the episode is cut
    by the horizon the last value is bootstrapped; a finished agent (or a
    terminated episode) contributes 0 beyond its end.
    """
    if ep.values is None:
        raise ValueError("gae needs values: collect episodes with a critic")
    B, T = ep.rewards.shape[:2]
    v = ep.values
    act = ep.active
    cut = np.zeros((B, T + 1), dtype=bool)
    cut[np.arange(B), ep.lengths] = ep.truncated  # horizon reached after the last step
    adv = np.zeros_like(ep.rewards)
    running = np.zeros((B,) + ep.rewards.shape[2:])
    for t in reversed(range(T)):
        cont = act[:, t + 1]
        boot = cont | (cut[:, t + 1, None] & act[:, t])
        delta = ep.rewards[:, t] + gamma * v[:, t + 1] * boot - v[:, t]
        running = delta + gamma * lam * cont * running
        running = np.where(act[:, t], running, 0.0)
        adv[:, t] = running
    return adv, adv + v[:, :T]
