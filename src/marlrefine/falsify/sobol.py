"""Scrambled Sobol sequence (space-filling baseline, and BO's initial design)."""

from __future__ import annotations

import numpy as np
from scipy.stats import qmc

from marlrefine.falsify.base import Falsifier


def sobol_points(dim: int, n: int, seed: int) -> np.ndarray:
    """The first ``n`` points (unit cube) of a scrambled Sobol sequence."""
    m = max(1, int(np.ceil(np.log2(max(n, 2)))))
    return qmc.Sobol(dim, scramble=True, seed=np.random.default_rng(seed)).random_base2(m)[:n]


class SobolFalsifier(Falsifier):
    """Walks one scrambled Sobol sequence, skipping points already evaluated or invalid."""

    method = "sobol"

    def _propose(self, n: int) -> np.ndarray:
        want = len(self.X) + n
        for factor in (4, 16, 64, 256):
            pts = self.space.from_unit(sobol_points(self.space.dim, want * factor, self.seed))
            if len(self.fresh(pts)) >= n:
                return pts
        return pts
