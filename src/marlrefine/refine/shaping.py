"""Penalty importance (Prop. 4.6) and the Type-1 / Type-2 rewards (Alg. 1 and 3).

Time index: the penalty for a violation at s' = s_{t+1} uses t' = t + 1 (the
index of s'), so ``φ_X(s') - t' <= -1`` for every violated state and the
penalty never vanishes (with the step index t, a boundary violation
φ = 0 at t = 0 would cost nothing).

φ_X(s') per agent is the sum, over the specs that agent violates at s', of
their (non-positive) robustness; attribution follows the scope: local, the
agent itself; mutual, both agents of the pair; global, every agent.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

from marlrefine.rl.rollout import Episodes


@dataclass(frozen=True)
class ShapingConfig:
    safety_factor: float = 2.0  # β_t = safety · r_t / (t' - φ), so β_t exceeds Prop. 4.6's bound
    beta_floor: float = 1.0  # β when the bound is <= 0 (r_t <= 0)
    beta_cap: float = 100.0
    delta: float = 3.0  # Type-2 reward for each safe step beyond the saddle state
    # How the penalty grows with time: t_w = 1 + time_weight·(t' - 1). 1 is the paper's β(φ - t);
    # 0 keeps it at β(φ - 1), so that delaying a violation (Type-2's first step towards avoiding
    # it) is not punished by a larger penalty.
    time_weight: float = 0.0


def importance_factor(reward: np.ndarray, phi: np.ndarray, t: np.ndarray, safety_factor: float = 2.0,
                      floor: float = 1.0, cap: float = 100.0) -> np.ndarray:
    """β_t per Prop. 4.6: β > r_t / -(φ_X(s') - t'), times a safety factor, clipped to [floor, cap].

    Finite everywhere: with t' >= 1 and φ <= 0 the denominator t' - φ is >= 1.
    """
    reward, phi, t = np.broadcast_arrays(np.asarray(reward, float), np.asarray(phi, float), np.asarray(t, float))
    denom = np.maximum(t - np.minimum(phi, 0.0), 1.0)
    bound = np.maximum(reward, 0.0) / denom
    return np.clip(safety_factor * bound, floor, cap)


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
        beta = importance_factor(r, phi, t1, cfg.safety_factor, cfg.beta_floor, cfg.beta_cap) if use_beta else 1.0
        return np.where(violated, r + beta * (phi - t1), r)
    return shape


def type2_reward(cfg: ShapingConfig):
    """Alg. 3, from the saddle state on: only safety is the objective (paper §4 step 3).
    δ for every step whose s' violates no spec, β_t (φ_X(s') - t') when one is violated;
    the task reward is not included beyond the saddle (φ ≈ 0)."""
    def shape(ep: Episodes) -> np.ndarray:
        violated, phi, _ = violation_terms(ep)
        r = ep.env_rewards
        t1 = penalty_time(cfg, r.shape[1])
        beta = importance_factor(r, phi, t1, cfg.safety_factor, cfg.beta_floor, cfg.beta_cap)
        return np.where(violated, beta * (phi - t1), cfg.delta)
    return shape
