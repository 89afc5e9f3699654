"""Penalty importance (Prop. 4.6) and the Type-1 / Type-2 rewards (Alg. 1 and 3).

Time index: the penalty for a violation at s' = s_{t+1} uses t' = t + 1 (the
index of s'), so ``φ_X(s') - t' <= -1`` for every violated state and the
penalty never vanishes (with the step index t, a boundary violation
φ = 0 at t = 0 would cost nothing).

φ_X(s') per agent is the sum, over the specs that agent violates at s', of
their (non-positive) robustness; attribution follows the scope: local, the
agent itself; mutual, both agents of the pair; global, every agent.

β (Prop. 4.6 asks for β_h > r_h / (t'_h - φ_h) at every violated step h) comes in two forms:

* ``"episode"`` (default): one β per episode and agent, the safety factor times the largest
  φ-free bound max(r_h, 0) / t'_h over the episode's violated steps. Since φ_h <= 0, that bound is
  at least r_h / (t'_h - φ_h) whatever the margin, so Prop. 4.6 holds at every step, and as β does
  not depend on φ the penalty β (φ - t') still grows with the violation margin (paper §4: "the
  penalty increases with an increase in the margin of violation").
* ``"step"``: β_h = safety · max(r_h, 0) / (t'_h - φ_h) per step (earlier releases). Where r_h > 0
  the penalty is then β_h (φ_h - t'_h) = -safety · r_h whatever φ_h is: the margin cancels.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from marlrefine.ranges import WEIGHT, Range, check_ranges
from marlrefine.rl.rollout import Episodes


@dataclass(frozen=True)
class ShapingConfig:
    safety_factor: float = 2.0  # β = safety · Prop. 4.6's bound, so β exceeds it
    beta: str = "episode"  # "episode" (φ-free, the margin kept) or "step" (per step, the margin cancels)
    beta_floor: float = 1.0  # β when the bound is <= 0 (r_t <= 0)
    beta_cap: float = 100.0
    delta: float = 3.0  # Type-2 reward for each safe step beyond the saddle state
    # How the penalty grows with time: t_w = 1 + time_weight·(t' - 1). 1 is the paper's β(φ - t);
    # 0 keeps it at β(φ - 1), so that delaying a violation (Type-2's first step towards avoiding
    # it) is not punished by a larger penalty.
    time_weight: float = 0.0

    def __post_init__(self):
        check_ranges(self, {"safety_factor": Range(1, 1e6, low_open=True), "beta_floor": Range(0, 1e6, low_open=True),
                            "beta_cap": Range(0, 1e6, low_open=True), "delta": WEIGHT, "time_weight": Range(0, 1e3)})
        if self.beta not in ("episode", "step"):
            raise ValueError(f"beta must be 'episode' (one β per episode, the margin kept) or 'step', got '{self.beta}'")
        if self.safety_factor <= 1 or not 0 < self.beta_floor <= self.beta_cap:
            raise ValueError("safety_factor must be > 1 and 0 < beta_floor <= beta_cap")


def importance_factor(reward: np.ndarray, phi: np.ndarray, t: np.ndarray, safety_factor: float = 2.0,
                      floor: float = 1.0, cap: float = 100.0) -> np.ndarray:
    """β_t per Prop. 4.6: β > r_t / -(φ_X(s') - t'), times a safety factor, clipped to [floor, cap].

    Finite everywhere: with t' >= 1 and φ <= 0 the denominator t' - φ is >= 1.
    """
    reward, phi, t = np.broadcast_arrays(np.asarray(reward, float), np.asarray(phi, float), np.asarray(t, float))
    denom = np.maximum(t - np.minimum(phi, 0.0), 1.0)
    bound = np.maximum(reward, 0.0) / denom
    return np.clip(safety_factor * bound, floor, cap)


def episode_importance(reward: np.ndarray, violated: np.ndarray, t: np.ndarray, safety_factor: float = 2.0,
                       floor: float = 1.0, cap: float = 100.0) -> np.ndarray:
    """(B,1,M) β per episode and agent: safety · max over the violated steps h of max(r_h, 0) / t'_h,
    clipped to [floor, cap]. It exceeds Prop. 4.6's bound r_h / (t'_h - φ_h) at every violated step
    for every φ_h <= 0, and does not depend on φ, so β (φ - t') keeps the violation margin."""
    reward, t = np.broadcast_arrays(np.asarray(reward, float), np.asarray(t, float))
    bound = np.where(violated, np.maximum(reward, 0.0) / np.maximum(t, 1.0), 0.0)
    return np.clip(safety_factor * bound.max(axis=1, keepdims=True), floor, cap)


def beta_of(cfg: ShapingConfig, reward: np.ndarray, phi: np.ndarray, violated: np.ndarray, t: np.ndarray) -> np.ndarray:
    """β of ``cfg.beta``'s form, broadcastable to (B,T,M)."""
    if cfg.beta == "episode":
        return episode_importance(reward, violated, t, cfg.safety_factor, cfg.beta_floor, cfg.beta_cap)
    return importance_factor(reward, phi, t, cfg.safety_factor, cfg.beta_floor, cfg.beta_cap)


def violation_terms(ep: Episodes, specs: Sequence[str] | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per step and agent at s' = s_{t+1}: violated (B,T,M), φ_X (B,T,M) and min robustness (B,T,M)."""
    names = list(ep.robustness) if specs is None else list(specs)
    T = ep.env_rewards.shape[1]
    violated = np.zeros(ep.env_rewards.shape, dtype=bool)
    phi = np.zeros(ep.env_rewards.shape)
    lowest = np.full(ep.env_rewards.shape, np.inf)
    for name in names:
        bad = ~ep.satisfied[name][:, 1:T + 1]
        rob = ep.robustness[name][:, 1:T + 1]
        violated |= bad
        phi += np.where(bad, np.minimum(rob, 0.0), 0.0)
        lowest = np.minimum(lowest, rob)
    return violated, phi, lowest


def penalty_time(cfg: ShapingConfig, T: int) -> np.ndarray:
    """(1,T,1) the time term t_w of the penalty for s' = s_1 .. s_T."""
    t1 = np.arange(1, T + 1, dtype=np.float64)
    return (1.0 + cfg.time_weight * (t1 - 1.0))[None, :, None]


def type1_reward(cfg: ShapingConfig, use_beta: bool = True):
    """Alg. 1: r + β_t (φ_X(s') - t') where a spec is violated at s', else r.

    ``use_beta=False`` gives Policy A's penalty (β = 1, "without importance").
    """
    def shape(ep: Episodes) -> np.ndarray:
        violated, phi, _ = violation_terms(ep)
        r = ep.env_rewards
        t1 = penalty_time(cfg, r.shape[1])
        beta = beta_of(cfg, r, phi, violated, t1) if use_beta else 1.0
        return np.where(violated, r + beta * (phi - t1), r)
    return shape


def safe_finishes(ep: Episodes, violated: np.ndarray) -> np.ndarray:
    """(B,T,M) the steps at which an agent finishes its task safely, leaving the episode before
    the horizon: it acts at t and not at t+1 while the episode goes on (the grid world's agent on
    the goal), or the episode ends in success before the horizon; and s_{t+1} violates nothing."""
    T = violated.shape[1]
    acts, acts_next = ep.active[:, :T], ep.active[:, 1:T + 1]
    last = np.arange(T)[None, :, None] == (ep.lengths[:, None, None] - 1)
    early_success = (ep.success & ~ep.truncated)[:, None, None]
    return acts & ((~acts_next & ~last) | (last & early_success)) & ~violated


def type2_reward(cfg: ShapingConfig):
    """Alg. 3, from the saddle state on: only safety is the objective (paper §4 step 3).
    δ for every step whose s' violates no spec, β_t (φ_X(s') - t') when one is violated;
    the task reward is not included beyond the saddle (φ ≈ 0).

    Beyond the paper: where the env keeps its clock (``Episodes.steps_left``), an agent that
    finishes safely (:func:`safe_finishes`) is also paid δ for each step it leaves before the
    horizon. Without it, reaching the goal forfeits the δ of those steps, so stopping short of
    the goal pays more than finishing (docs/loop.md, "Type-2 on the grid world")."""
    def shape(ep: Episodes) -> np.ndarray:
        violated, phi, _ = violation_terms(ep)
        r = ep.env_rewards
        t1 = penalty_time(cfg, r.shape[1])
        shaped = np.where(violated, beta_of(cfg, r, phi, violated, t1) * (phi - t1), cfg.delta)
        if ep.steps_left is None:
            return shaped
        left = np.maximum(ep.steps_left[:, None, None] - np.arange(1, r.shape[1] + 1)[None, :, None], 0)
        return shaped + np.where(safe_finishes(ep, violated), cfg.delta * left, 0.0)
    return shape
