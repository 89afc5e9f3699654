"""The falsifier interface (paper §3.2): ``ask(n)`` proposes initial
parameters, ``tell(params, values)`` reports their robustness per conjunct.

Every proposal is a pure function of (seed, history), so a campaign that is
interrupted and resumed by telling the stored history again proposes exactly
what an uninterrupted one would have.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from marlrefine.envs.base import ParamSpace

METHODS = ("bo", "random", "sobol")  # the falsifiers of make_falsifier, the one list of their names


@dataclass(frozen=True)
class BODefaults:
    """The BO falsifier's defaults, defined once: ``BOFalsifier`` and ``[falsify]`` read them."""

    initial: int = 10  # Sobol initial design
    candidates: int = 2048  # Sobol candidate set of the acquisition
    exclusion_radius: float = 0.05  # unit-cube ball removed around each counterexample; the dedup distance
    mc_samples: int = 128
    acquisition: str = "fast"  # by measurement (BENCHMARKS.md): the recall of "qlogei" at a tenth of its time


BO = BODefaults()


class Falsifier(ABC):
    """Base class: history, de-duplication and validity filtering."""

    method: str = "base"
    # True where ask() depends on the asks before it, not only on what was told (BO's fast
    # acquisition warm-starts each GP fit from the last): a resumed campaign then asks again for
    # each stored batch before telling it, so that it continues as the uninterrupted one would
    history_dependent: bool = False

    def __init__(self, space: ParamSpace, seed: int = 0):
        self.space, self.seed = space, int(seed)
        self.X = np.empty((0, space.dim))  # evaluated params
        self.Y = np.empty((0, 0))  # (n,K) robustness per conjunct
        self.violated = np.empty(0, dtype=bool)
        self._seen: set[bytes] = set()

    # -- the public protocol ---------------------------------------------- #
    def ask(self, n: int) -> np.ndarray:
        """Up to ``n`` new, valid, never-evaluated parameter rows (fewer only when the space is exhausted)."""
        if n < 1:
            return np.empty((0, self.space.dim))
        out = self.fresh(self._propose(n))
        if len(out) < n and self.space.integer.all():  # nearly exhausted grid: take the rest in random order
            rest = self.space.enumerate()
            rest = rest[self.step_rng(salt=7).permutation(len(rest))]
            out = self.fresh(np.concatenate([out, rest]))
        return out[:n]

    def tell(self, params: np.ndarray, values: np.ndarray, violated: np.ndarray | None = None) -> None:
        """Record robustness ``values`` (n,K); ``violated`` defaults to ``min(values) < 0`` (pass it for a
        spec with a disjunction, whose columns compose by its min / max tree)."""
        params = self.space.check_shape(params)
        values = np.asarray(values, dtype=np.float64)
        if values.ndim == 1:
            values = values[:, None]
        if len(values) != len(params):
            raise ValueError(f"tell: {len(params)} params but {len(values)} value rows")
        if self.Y.size and values.shape[1] != self.Y.shape[1]:
            raise ValueError(f"tell: {values.shape[1]} conjuncts, earlier {self.Y.shape[1]}")
        violated = values.min(axis=1) < 0 if violated is None else np.asarray(violated, dtype=bool)
        self.X = np.concatenate([self.X, params])
        self.Y = values if not self.Y.size else np.concatenate([self.Y, values])
        self.violated = np.concatenate([self.violated, violated])
        self._seen.update(self._key(p) for p in params)

    @property
    def counterexamples(self) -> np.ndarray:
        return self.X[self.violated]

    # -- helpers for subclasses ------------------------------------------- #
    @abstractmethod
    def _propose(self, n: int) -> np.ndarray:
        """Candidate rows (may contain seen or invalid ones; ``ask`` filters)."""

    def step_rng(self, salt: int = 0) -> np.random.Generator:
        """A generator determined by the seed and how much has been told."""
        return np.random.default_rng([self.seed, len(self.X), salt])

    def _key(self, p: np.ndarray) -> bytes:
        return np.asarray(p, dtype=np.float64).round(12).tobytes()

    def fresh(self, params: np.ndarray) -> np.ndarray:
        """Rows that are valid, not yet evaluated and unique, in order."""
        params = self.space.clip(params) if len(params) else np.empty((0, self.space.dim))
        if not len(params):
            return params
        ok = self.space.valid(params)
        keep, seen = [], set(self._seen)
        for row, good in zip(params, ok):
            k = self._key(row)
            if good and k not in seen:
                seen.add(k)
                keep.append(row)
        return np.array(keep).reshape(-1, self.space.dim)
