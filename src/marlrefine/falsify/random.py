"""Uniform random search (baseline)."""

from __future__ import annotations

import numpy as np

from marlrefine.falsify.base import Falsifier


class RandomFalsifier(Falsifier):
    """Uniform draws from the parameter space; on integer spaces without replacement."""

    method = "random"

    def _propose(self, n: int) -> np.ndarray:
        rng = self.step_rng()
        out = np.empty((0, self.space.dim))
        for _ in range(50):
            out = np.concatenate([out, self.space.sample(4 * n, rng)])
            if len(self.fresh(out)) >= n:
                break
        return out
