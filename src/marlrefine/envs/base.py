"""Environment base types: the uncertain initial-state parameters and the
vectorised cooperative multi-agent env protocol every marlrefine env follows.
"""

from __future__ import annotations

import inspect
import itertools
import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from gymnasium import spaces

from marlrefine.errors import EnvError


def check_options(env_class: type, env_id: str, options: dict[str, Any]) -> dict[str, Any]:
    """``options`` if each has the type of its default in ``env_class.__init__`` (an int option
    takes an int, a float one a finite number, a list one a list); else a one-line EnvError.
    Unknown option names are left to the constructor call (``make_env`` reports them)."""
    params = inspect.signature(env_class).parameters
    for name, value in options.items():
        default = params[name].default if name in params else None
        if default is None or default is inspect.Parameter.empty:
            continue
        if isinstance(default, bool):
            ok, kind = isinstance(value, bool), "true or false"
        elif isinstance(default, int):
            ok, kind = isinstance(value, int) and not isinstance(value, bool), "an integer"
        elif isinstance(default, float):
            ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            kind = "a finite number"
        elif isinstance(default, str):
            ok, kind = isinstance(value, str), "a string"
        elif isinstance(default, (tuple, list)):
            ok, kind = isinstance(value, (tuple, list)), "a list"
        else:
            continue
        if not ok:
            shown = "" if isinstance(default, (tuple, list)) else f" (default {default!r})"
            raise EnvError(f"env '{env_id}': option '{name}' must be {kind}{shown}, got {value!r}")
    return options


class ParamSpace:
    """Box of uncertain initial-condition parameters (paper §3.2, [P_low, P_high]).

    ``integer`` marks parameters that take integer values; ``constraint`` is an
    optional vectorised predicate (n,P) -> (n,) bool for env-specific validity
    (e.g. grid-world start cells that are obstacles).
    """

    def __init__(self, names: Sequence[str], low: Sequence[float], high: Sequence[float],
                 integer: Sequence[bool] | None = None,
                 constraint: Callable[[np.ndarray], np.ndarray] | None = None):
        self.names = tuple(str(n) for n in names)
        self.low = np.asarray(low, dtype=np.float64).reshape(-1)
        self.high = np.asarray(high, dtype=np.float64).reshape(-1)
        P = len(self.names)
        if self.low.shape != (P,) or self.high.shape != (P,):
            raise EnvError(f"ParamSpace: {P} names but {self.low.size} low and {self.high.size} high bounds; "
                           f"give one bound per name")
        if len(set(self.names)) != P:
            raise EnvError(f"ParamSpace: duplicate parameter names in {self.names}")
        bad = [n for n, lo, hi in zip(self.names, self.low, self.high) if not lo <= hi]
        if bad:
            i = self.names.index(bad[0])
            raise EnvError(f"ParamSpace: bounds of '{bad[0]}' have low {self.low[i]} > high {self.high[i]}; swap them")
        self.integer = np.zeros(P, bool) if integer is None else np.asarray(integer, dtype=bool).reshape(P)
        self.constraint = constraint

    @property
    def dim(self) -> int:
        return len(self.names)

    def __repr__(self) -> str:
        parts = [f"{n}∈[{lo:g},{hi:g}]{'ℤ' if z else ''}"
                 for n, lo, hi, z in zip(self.names, self.low, self.high, self.integer)]
        return "ParamSpace(" + ", ".join(parts) + ")"

    def check_shape(self, params: np.ndarray) -> np.ndarray:
        params = np.asarray(params, dtype=np.float64)
        if params.ndim == 1:
            params = params[None]
        if params.ndim != 2 or params.shape[1] != self.dim:
            raise EnvError(f"params must have shape (n, {self.dim}) for {self.names}, got {params.shape}")
        return params

    def in_bounds(self, params: np.ndarray) -> np.ndarray:
        p = self.check_shape(params)
        ok = ((p >= self.low) & (p <= self.high)).all(axis=1)
        return np.asarray(ok & (np.where(self.integer, p == np.round(p), True)).all(axis=1))

    def valid(self, params: np.ndarray) -> np.ndarray:
        """(n,) bool: in bounds, integral where required, and the env's constraint holds."""
        p = self.check_shape(params)
        ok = self.in_bounds(p)
        if self.constraint is not None and ok.any():
            ok[ok] = np.asarray(self.constraint(p[ok]), dtype=bool)
        return ok

    def clip(self, params: np.ndarray) -> np.ndarray:
        p = np.clip(self.check_shape(params), self.low, self.high)
        return np.where(self.integer, np.round(p), p)

    def onto_faces(self, params: np.ndarray, fraction: float) -> np.ndarray:
        """``params`` with every coordinate within ``fraction`` of its range of a bound set to
        that bound (the nearer one): each point moved onto the faces of the box it lies close to."""
        p = self.check_shape(params)
        reach, below, above = fraction * (self.high - self.low), p - self.low, self.high - p
        to_low = (below < reach) & (below <= above)
        return np.where(to_low, self.low, np.where(above < reach, self.high, p))

    def narrowed(self, ranges: Mapping[str, Sequence[float]]) -> ParamSpace:
        """The same space with the named parameters' ranges narrowed to ``ranges`` ({name: [low,
        high]}, inside this box), the others as they are: e.g. the nominal conditions a policy is
        trained on, inside the box it is falsified on (``[train] start_box``)."""
        low, high = self.low.copy(), self.high.copy()
        for name, bounds in ranges.items():
            if name not in self.names:
                raise EnvError(f"'{name}' is not a parameter; use one of {', '.join(self.names)}")
            i = self.names.index(name)
            lo, hi = (float(b) for b in bounds)
            if not self.low[i] <= lo <= hi <= self.high[i]:
                raise EnvError(f"'{name}' = [{lo:g}, {hi:g}] must lie inside the box's "
                               f"[{self.low[i]:g}, {self.high[i]:g}] with low <= high")
            low[i], high[i] = lo, hi
        return ParamSpace(self.names, low.tolist(), high.tolist(), self.integer.tolist(), self.constraint)

    def to_unit(self, params: np.ndarray) -> np.ndarray:
        span = np.where(self.high > self.low, self.high - self.low, 1.0)
        return (self.check_shape(params) - self.low) / span

    def from_unit(self, u: np.ndarray) -> np.ndarray:
        """Map unit-cube points to the box (integers rounded)."""
        return self.clip(self.low + np.asarray(u, dtype=np.float64) * (self.high - self.low))

    def sample(self, n: int, rng: np.random.Generator) -> np.ndarray:
        """n valid parameter vectors drawn uniformly (rejection for the constraint)."""
        out = np.empty((0, self.dim))
        for _ in range(1000):
            size = (max(n, 16) * 2, self.dim)
            draw = rng.uniform(self.low, self.high, size=size)
            if self.integer.any():
                ints = rng.integers(self.low.astype(np.int64), self.high.astype(np.int64) + 1, size=size)
                draw = np.where(self.integer, ints, draw)
            out = np.concatenate([out, draw[self.valid(draw)]])
            if len(out) >= n:
                return out[:n]
        raise EnvError(f"ParamSpace.sample: found only {len(out)} of {n} valid points; is the constraint satisfiable?")

    def enumerate(self) -> np.ndarray:
        """All valid points of an all-integer space (exhaustive ground truth)."""
        if not self.integer.all():
            raise EnvError("ParamSpace.enumerate needs every parameter to be integer")
        axes = [np.arange(lo, hi + 1) for lo, hi in zip(self.low.astype(int), self.high.astype(int))]
        grid = np.array(list(itertools.product(*axes)), dtype=np.float64)
        return grid[self.valid(grid)]

    def grid(self, limit: int | None = None) -> np.ndarray | None:
        """Every valid point if all parameters are integer and the box holds at most ``limit``
        points (None: any number), else None: the finite spaces that can be enumerated."""
        if not self.integer.all():
            return None
        if limit is not None and np.prod(self.high - self.low + 1) > limit:
            return None
        return self.enumerate()

    def as_dict(self, params: np.ndarray) -> list[dict[str, float]]:
        p = self.check_shape(params)
        return [{n: (int(v) if z else float(v)) for n, v, z in zip(self.names, row, self.integer)} for row in p]


SIGNAL_KINDS = ("global", "agent", "pair")  # signal_shapes values: (B,), (B,M), (B,M,M)


class VecEnv(ABC):
    """B copies of a cooperative M-agent env stepped together with numpy arrays.

    Attributes every env sets: ``num_envs`` (B), ``n_agents`` (M),
    ``agent_names``, ``observation_space`` / ``action_space`` (per agent),
    ``state_dim``, ``horizon``, ``param_space``, ``signal_shapes`` (name ->
    "global" | "agent" | "pair"), ``env_id``.

    ``step`` returns ``obs (B,M,O), reward (B,M), done (B,), info`` with
    ``info["success"]`` (B,) (task completed, valid where done),
    ``info["truncated"]`` (B,) (ended by the horizon) and ``info["active"]``
    (B,M) (which agents still act at the next step).
    """

    env_id: str
    num_envs: int
    n_agents: int
    agent_names: tuple[str, ...]
    observation_space: spaces.Space
    action_space: spaces.Space
    state_dim: int
    horizon: int
    param_space: ParamSpace
    signal_shapes: dict[str, str]

    @abstractmethod
    def reset(self, seed: int | Sequence[int] | None = None, params: np.ndarray | None = None) -> np.ndarray:
        """Start B episodes; ``params`` (B,P) fixes the uncertain initial conditions,
        else they are drawn from ``param_space`` with the seed. Returns obs (B,M,O)."""

    @abstractmethod
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        """Advance every live copy; finished copies stay frozen with zero reward."""

    def close(self) -> None:  # noqa: B027 (a no-op by default, not abstract: numpy envs hold nothing)
        """Release what the copies hold (worker processes, simulators); nothing for numpy envs."""

    @abstractmethod
    def signals(self) -> dict[str, np.ndarray]:
        """Signals of the current state: (B,) global, (B,M) per agent, (B,M,M) per pair."""

    @abstractmethod
    def state(self) -> np.ndarray:
        """(B,S) global state for the centralised critic."""

    @abstractmethod
    def active(self) -> np.ndarray:
        """(B,M) bool: agents that act at the next step."""

    @abstractmethod
    def snapshot(self) -> dict[str, np.ndarray]:
        """An exact copy of the full simulator state (restore() returns to it)."""

    @abstractmethod
    def restore(self, snapshot: dict[str, np.ndarray]) -> np.ndarray:
        """Return to a snapshot; gives the observations of that state."""

    def steps_left(self) -> np.ndarray | None:
        """(B,) steps each copy may still take before the horizon, where the env keeps its own
        clock (a copy restored from a snapshot has fewer than ``horizon``); None where it does not.
        Type-2's reward reads it to pay a safe finish for the steps it leaves
        (:func:`marlrefine.refine.shaping.type2_reward`), and counts an agent that stops acting
        before the episode ends as finished: give it only where that is so (the grid world's
        agent on the goal), not where agents drop out by failing."""
        return None

    def task_measures(self, signals: dict[str, np.ndarray], lengths: np.ndarray) -> dict[str, np.ndarray]:
        """Per-episode task figures (name -> (B,)) from collected signals (B,T+1,...) and the
        episode lengths, e.g. how far a package was carried; ``marlrefine evaluate`` reports them
        under ``task``. The default has none."""
        return {}

    def reset_copies(self, index: np.ndarray, seeds: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Start new episodes in copies ``index`` only, from ``params`` (k,P) and ``seeds`` (k,); the
        other copies are untouched. Returns the observations (B,M,O) of every copy.

        This default resets every copy and puts the others back from a snapshot, which needs a
        snapshot of per-copy arrays (leading dimension B), as the numpy envs have; envs that can
        reset one copy (the PettingZoo adapter) override it.
        """
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        before = self.snapshot()
        params = self.param_space.check_shape(params)
        full_seeds = np.zeros(self.num_envs, dtype=np.int64)
        full_params = np.repeat(params[:1], self.num_envs, axis=0)  # rows put back below: any valid row
        full_seeds[index], full_params[index] = seeds, params
        self.reset(seed=full_seeds.tolist(), params=full_params)
        after = self.snapshot()
        mask = np.zeros(self.num_envs, dtype=bool)
        mask[index] = True
        mixed = {}
        for k, old in before.items():
            old, new = np.asarray(old), np.asarray(after[k])
            if old.shape[:1] != (self.num_envs,):
                raise EnvError(f"{self.env_id}: reset_copies needs per-copy snapshot arrays; '{k}' has shape "
                               f"{old.shape}")
            mixed[k] = np.where(mask.reshape((-1,) + (1,) * (old.ndim - 1)), new, old)
        return self.restore(mixed)

    def check_actions(self, actions: np.ndarray) -> np.ndarray:
        """Validate the (B,M,...) action array against the per-agent action space."""
        actions = np.asarray(actions)
        want = (self.num_envs, self.n_agents) + tuple(self.action_space.shape or ())
        if actions.shape != want:
            raise EnvError(f"{self.env_id}: actions must have shape {want} (B, M, action dims), got {actions.shape}")
        if isinstance(self.action_space, spaces.Discrete):
            if not np.issubdtype(actions.dtype, np.integer) or (actions < 0).any() or (actions >= self.action_space.n).any():
                raise EnvError(f"{self.env_id}: discrete actions must be integers in [0, {self.action_space.n})")
        return actions

    def resolve_params(self, seed, params) -> np.ndarray:
        """Checked (B,P) params: given ones validated, else sampled from the seed."""
        if params is None:
            rng = np.random.default_rng(seed if seed is None or isinstance(seed, int | np.integer) else list(seed))
            return self.param_space.sample(self.num_envs, rng)
        return self.checked_params(params, self.num_envs)

    def checked_params(self, params, rows: int) -> np.ndarray:
        """``params`` as a (rows,P) array of valid starts, else a one-line EnvError naming the first bad row."""
        p = self.param_space.check_shape(params)
        if p.shape[0] != rows:
            raise EnvError(f"{self.env_id}: {p.shape[0]} parameter rows for {rows} envs; give one row per env")
        bad = ~self.param_space.valid(p)
        if bad.any():
            row = self.param_space.as_dict(p[bad][:1])[0]
            raise EnvError(f"{self.env_id}: invalid initial parameters {row} (out of bounds, non-integer, "
                           f"or violating the env's constraint); see {self.param_space}")
        return p
