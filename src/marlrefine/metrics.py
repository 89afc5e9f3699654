"""Measurements of paper §5: D_v (Eq. 7), nominal return kept, correction rates."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from marlrefine.envs.base import VecEnv
from marlrefine.rl.evaluate import rollout_batches
from marlrefine.rl.networks import Policy
from marlrefine.rl.rollout import Episodes


@dataclass
class Distance:
    mean: float
    std: float
    n: int
    per_episode: np.ndarray


def _padded_states(ep: Episodes, T: int) -> np.ndarray:
    """(B,T,S) visited states s_0..s_len, the shorter padded with its last state."""
    idx = np.minimum(np.arange(T)[None, :], ep.lengths[:, None])
    return np.take_along_axis(ep.states, idx[..., None], axis=1)


def policy_distance(env: VecEnv, old: Policy, new: Policy, params: np.ndarray, seeds: np.ndarray) -> Distance:
    """D_v(π_old || π_new), Eq. 7: per start, sqrt(Σ_t ||s_t - s'_t||²) over the global states
    visited by both policies from the same start and seed (deterministic actions); mean ± std."""
    n = len(params)
    per = []
    for (ea, keep), (eb, _) in zip(rollout_batches(env, old, params, seeds), rollout_batches(env, new, params, seeds)):
        T = int(max(ea.lengths.max(), eb.lengths.max())) + 1
        d = _padded_states(ea, T) - _padded_states(eb, T)
        per.append(np.sqrt((d.astype(np.float64) ** 2).sum(axis=(1, 2)))[keep])
    per = np.concatenate(per)
    return Distance(float(per.mean()), float(per.std()), n, per)


def mean_return(env: VecEnv, policy: Policy, params: np.ndarray, seeds: np.ndarray) -> float:
    return float(np.concatenate([ep.returns()[keep] for ep, keep in rollout_batches(env, policy, params, seeds)]).mean())


def corrected_pct(violated_after: np.ndarray, recoverable: np.ndarray) -> float:
    """Percentage of the recoverable counterexamples that no longer violate any spec."""
    if not recoverable.any():
        return 100.0
    return float(100.0 * (~violated_after[recoverable]).mean())
