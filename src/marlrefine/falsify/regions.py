"""Where the falsifier's model predicts violations: starts to train on beside the points found.

Beyond the paper (issue 16, item 4): a campaign's evaluations fit one GP per column (predicate)
of the spec (as the BO falsifier's ``fast`` acquisition does); over a Sobol candidate set and a
cloud around the lowest evaluations (or every point of a small integer space) the probability
that the spec is violated is, without a disjunction,

    P(min_k y_k < 0) = 1 - prod_k Phi(mu_k / sigma_k)

from the independent posterior marginals, and with one the same composed by the spec's
min / max tree (``marlrefine.specs.holds_probability``). The candidates with that probability at least
``threshold`` are the predicted violation region. Type-1 refinement may draw starts there
(``[refine] region_starts``), so it corrects a region rather than isolated points.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.special import ndtr

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify.bo import finite_robustness, fit_conjunct_gps, posterior_marginals
from marlrefine.falsify.sobol import sobol_points
from marlrefine.specs import GPTree, compose, holds_probability


def violation_probability(space: ParamSpace, params: np.ndarray, conjuncts: np.ndarray, at: np.ndarray,
                          seed: int = 0, tree: GPTree | None = None) -> np.ndarray:
    """P(spec violated) at the rows ``at`` under GPs fitted to the evaluations (``params`` (n, P),
    ``conjuncts`` (n, K) robustness per column, composed by ``tree``, None: their min); the fit
    is seeded by ``seed``."""
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        models = fit_conjunct_gps(space.to_unit(params), finite_robustness(conjuncts))
        mean, std = posterior_marginals(models, torch.as_tensor(space.to_unit(at), dtype=torch.float64))
    if tree is not None:
        return 1.0 - holds_probability(tree, ndtr(mean / std))
    return 1.0 - ndtr(mean / std).prod(axis=-1)  # Phi(mu/sigma): each conjunct holds


def predicted_violations(space: ParamSpace, params: np.ndarray, conjuncts: np.ndarray, n: int, *,
                         threshold: float = 0.2, candidates: int = 4096, spacing: float = 0.05,
                         seed: int = 0, tree: GPTree | None = None) -> np.ndarray:
    """Up to ``n`` candidate starts with P(violated) >= ``threshold``, most probable first, no two
    closer than ``spacing`` in the unit cube and none already evaluated; (m, P), m <= n."""
    if n < 1 or len(params) < 2:
        return np.empty((0, space.dim))
    grid = space.grid()
    if grid is not None and len(grid) <= candidates:
        cand = grid
    else:  # Sobol points over the box, and a cloud around each of the n lowest evaluations (rare
        # violations sit in small corners that a space-filling set alone hardly reaches)
        lowest = conjuncts.min(axis=1) if tree is None else compose(tree, conjuncts)
        low = space.to_unit(params[np.argsort(lowest, kind="stable")[:n]])
        rng = np.random.default_rng(seed)
        cloud = np.clip(np.repeat(low, 16, axis=0) + rng.normal(0.0, 2 * spacing, (16 * len(low), space.dim)), 0, 1)
        cand = space.from_unit(np.concatenate([sobol_points(space.dim, candidates, seed), cloud]))
    cand = cand[space.valid(cand)]
    seen = {np.asarray(p, dtype=np.float64).round(12).tobytes() for p in params}
    cand = cand[[c.round(12).tobytes() not in seen for c in np.asarray(cand, dtype=np.float64)]]
    if not len(cand):
        return np.empty((0, space.dim))
    p = violation_probability(space, params, conjuncts, cand, seed, tree)
    order = [k for k in np.argsort(-p, kind="stable") if p[k] >= threshold]
    u, chosen = space.to_unit(cand), list[int]()
    for k in order:
        if len(chosen) == n:
            break
        if not chosen or (((u[chosen] - u[k]) ** 2).sum(-1) > spacing ** 2).all():
            chosen.append(k)
    return cand[chosen]
