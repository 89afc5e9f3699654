"""Measurements of paper §5: D_v (Eq. 7), nominal return kept, correction rates."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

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
    returns_old: np.ndarray  # (n,) each start's return under π_old and π_new, from the same
    returns_new: np.ndarray  # rollouts (deterministic, batch-invariant: what mean_return gives)
    normalised: dict[str, Any] | None = None  # mean, std of the normalised form (see policy_distance)


def _padded_states(ep: Episodes, T: int) -> np.ndarray:
    """(B,T,S) visited states s_0..s_len, the shorter padded with its last state."""
    idx = np.minimum(np.arange(T)[None, :], ep.lengths[:, None])
    return np.take_along_axis(ep.states, idx[..., None], axis=1)


def policy_distance(env: VecEnv, old: Policy, new: Policy, params: np.ndarray, seeds: np.ndarray,
                    n_nominal: int | None = None) -> Distance:
    """D_v(π_old || π_new), Eq. 7: per start, sqrt(Σ_t ||s_t - s'_t||²) over the global states
    visited by both policies from the same start and seed (deterministic actions); mean ± std.

    Padding: both state sequences run to T = the longer episode's length + 1 states, the shorter
    one repeating its last state. Eq. 7's sum then grows with the horizon and the state's size
    and units, so ``normalised`` also gives, per start, the root mean square over those T steps
    and the S state dimensions of (s_t - s'_t) / σ, σ the per-dimension standard deviation of the
    states π_old visits from the first ``n_nominal`` starts (the nominal ones; all when None;
    a dimension that never varies there counts with σ = 1): comparable across envs.
    """
    n = len(params)
    n_nominal = n if n_nominal is None else n_nominal
    per_l, sq_l, steps_l = list[np.ndarray](), list[np.ndarray](), list[np.ndarray]()
    ret_old, ret_new = list[np.ndarray](), list[np.ndarray]()
    moments: np.ndarray | None = None
    offset = 0  # (count, Σ s, Σ s²) of π_old's visited nominal states; rows done
    for (ea, keep), (eb, _) in zip(rollout_batches(env, old, params, seeds), rollout_batches(env, new, params, seeds)):
        T = int(max(ea.lengths.max(), eb.lengths.max())) + 1
        d = (_padded_states(ea, T) - _padded_states(eb, T)).astype(np.float64)
        per_l.append(np.sqrt((d ** 2).sum(axis=(1, 2)))[keep])
        sq_l.append((d ** 2).sum(axis=1)[keep])
        steps_l.append(np.full(len(per_l[-1]), T))
        ret_old.append(ea.returns()[keep])
        ret_new.append(eb.returns()[keep])
        rows = np.arange(len(ea.lengths))[keep]
        rows = rows[offset + rows < n_nominal]
        offset += len(per_l[-1])
        visited = np.arange(ea.states.shape[1])[None, :] <= ea.lengths[rows, None]  # s_0 .. s_len of π_old
        states = ea.states[rows][visited].astype(np.float64)
        part = np.stack([np.full(states.shape[1], len(states), float), states.sum(0), (states ** 2).sum(0)])
        moments = part if moments is None else moments + part
    per, sq_per_dim, steps = np.concatenate(per_l), np.concatenate(sq_l), np.concatenate(steps_l)
    assert moments is not None  # at least one batch
    count, total, total_sq = moments
    var = total_sq / np.maximum(count, 1) - (total / np.maximum(count, 1)) ** 2
    sigma = np.sqrt(np.maximum(var, 0.0))
    sigma = np.where(sigma > 1e-8, sigma, 1.0)
    norm = np.sqrt((sq_per_dim / sigma ** 2).sum(axis=1) / (steps * sq_per_dim.shape[1]))
    return Distance(float(per.mean()), float(per.std()), n, per, np.concatenate(ret_old), np.concatenate(ret_new),
                    {"mean": float(norm.mean()), "std": float(norm.std()), "n": n})


def return_kept(return_old: float, return_new: float) -> float | None:
    """The share of π_old's nominal return that π_new keeps: 1 + (R_new - R_old) / |R_old|.

    Where R_old > 0 this is R_new / R_old. Where R_old < 0 (a reward that is a cost, as MPE's)
    the plain ratio would rise above 1 as π_new gets worse; this form stays below 1 then (R_new
    twice as negative gives 0). None where R_old is 0."""
    if return_old > 0:
        return return_new / return_old
    if return_old < 0:
        return 1.0 + (return_new - return_old) / -return_old
    return None


def mean_return(env: VecEnv, policy: Policy, params: np.ndarray, seeds: np.ndarray) -> float:
    return float(np.concatenate([ep.returns()[keep] for ep, keep in rollout_batches(env, policy, params, seeds)]).mean())


def corrected_pct(violated_after: np.ndarray, recoverable: np.ndarray) -> float:
    """Percentage of the recoverable counterexamples that no longer violate any spec."""
    if not recoverable.any():
        return 100.0
    return float(100.0 * (~violated_after[recoverable]).mean())


def corrected_pct_all(violated_after: np.ndarray) -> float:
    """The paper's basis: percentage of all counterexamples, irrecoverable ones included (which
    count as not corrected), that no longer violate any spec (its ant: (185 - 10) / 185 = 94.5 %)."""
    if not len(violated_after):
        return 100.0
    return float(100.0 * (~np.asarray(violated_after)).mean())
