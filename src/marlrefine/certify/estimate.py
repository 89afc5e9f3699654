"""Violation probability over the parameter box, with 95 % intervals (``marlrefine certify``).

The target is p = P(violation) when the initial conditions are uniform on the box (on a finite
space: uniform over its valid points). Three estimators:

- **exact** (finite spaces): every valid point once; p is the violated fraction, low = high = p.
- **mc**: n i.i.d. uniform draws, k violated; p = k/n with the Clopper–Pearson interval.
- **is** (adaptive importance sampling by the cross-entropy method, as in rare-event testing of
  autonomous vehicles, O'Kelly et al. 2018): proposals in the unit cube are *defensive* mixtures
  ``q = alpha * uniform + (1 - alpha) * prod_j TN(mu_j, sigma_j; [0, 1])``. Stage 0 draws from the
  uniform prior; each later stage refits (mu, sigma) to the likelihood-ratio-weighted elite (the
  ``elite`` fraction of lowest robustness, or every violation once there are enough; sigma
  widened by ``WIDEN``), one chain per spec, started from the falsifier's lowest points if given.
  The final stage draws from every chain's last proposal; its estimate uses the
  balance-heuristic weight ``w = p(x) / sum_c (n_c / n) q_c(x)`` (multiple importance sampling),
  unbiased under the prior for every spec and for "any". The interval is the normal one on the
  weighted indicators; with no violation in the final stage it is [0, -ln(0.05) / (alpha n)]
  (each draw hits the violation set with probability >= alpha p). On a finite space the same
  densities are normalised over the valid points, so the proposals are distributions on them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri
from scipy.stats import beta as beta_dist

Z95 = 1.959963984540054
DEFENSIVE = 0.2  # alpha: the uniform share of every proposal (bounds every weight by 1 / alpha)
SIGMA_FLOOR = 0.02  # a proposal never narrows below this (unit-cube) width
# the fitted widths are widened by this factor: the weights vary less across the violation set
# (a proposal flat over it is the zero-variance one), at the price of fewer hits
WIDEN = 2.0


def clopper_pearson(k: int, n: int, level: float = 0.95) -> tuple[float, float]:
    """Exact binomial interval for k successes in n trials."""
    if n <= 0:
        return 0.0, 1.0
    a = (1 - level) / 2
    low = 0.0 if k == 0 else float(beta_dist.ppf(a, k, n - k + 1))
    high = 1.0 if k == n else float(beta_dist.ppf(1 - a, k + 1, n - k))
    return low, high


def weighted_interval(weights: np.ndarray, hits: np.ndarray, alpha: float = DEFENSIVE) -> tuple[float, float, float]:
    """(p, low, high) from importance weights and violation indicators of i.i.d. proposal draws.

    The weighted mean is unbiased but can exceed 1 where nearly every start fails (a π_old that
    leaves the path everywhere gave 1.0104); p is reported clipped to the interval, a probability."""
    n = len(weights)
    if n == 0:
        return 0.0, 0.0, 1.0
    f = np.where(hits, weights, 0.0)
    p = float(f.mean())
    if not hits.any():
        return 0.0, 0.0, min(1.0, -math.log(0.05) / (alpha * n))
    se = float(f.std(ddof=1) / math.sqrt(n)) if n > 1 else p
    low, high = np.clip([p - Z95 * se, p + Z95 * se], 0.0, 1.0)
    return float(np.clip(p, low, high)), float(low), float(high)


@dataclass(frozen=True)
class Proposal:
    """A defensive truncated-normal mixture on the unit cube: alpha uniform, 1 - alpha the product
    of TN(mu_j, sigma_j; [0, 1])."""

    mu: np.ndarray
    sigma: np.ndarray
    alpha: float = DEFENSIVE

    def density(self, u: np.ndarray) -> np.ndarray:
        """Density at unit-cube rows ``u`` (n, d) against the uniform (which is 1)."""
        mass = ndtr((1 - self.mu) / self.sigma) - ndtr(-self.mu / self.sigma)  # (d,)
        z = (u - self.mu) / self.sigma
        tn = np.exp(-0.5 * z ** 2) / (math.sqrt(2 * math.pi) * self.sigma * mass)
        return np.asarray(self.alpha + (1 - self.alpha) * tn.prod(axis=1))

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n unit-cube rows from the mixture."""
        d = len(self.mu)
        out = rng.random((n, d))
        focused = rng.random(n) >= self.alpha
        k = int(focused.sum())
        if k:  # inverse-CDF draws of the truncated normals
            lo, hi = ndtr(-self.mu / self.sigma), ndtr((1 - self.mu) / self.sigma)
            v = lo + rng.random((k, d)) * (hi - lo)
            out[focused] = np.clip(self.mu + self.sigma * ndtri(np.clip(v, 1e-300, 1 - 1e-16)), 0.0, 1.0)
        return out


def cross_entropy_fit(u: np.ndarray, robustness: np.ndarray, weights: np.ndarray, elite: float = 0.1,
                      min_elite: int = 10) -> Proposal:
    """The next proposal: (mu, sigma) of the weighted elite, the draws with the lowest robustness
    (all violations if at least ``min_elite`` violate, else the ``elite`` fraction)."""
    order = np.argsort(robustness, kind="stable")
    n_bad = int((robustness < 0).sum())
    take = order[:n_bad] if n_bad >= min_elite else order[:max(min_elite, int(math.ceil(elite * len(u))))]
    w = weights[take] / weights[take].sum()
    mu = (w[:, None] * u[take]).sum(0)
    sigma = np.sqrt((w[:, None] * (u[take] - mu) ** 2).sum(0))
    return Proposal(mu, np.maximum(WIDEN * sigma, SIGMA_FLOOR))
