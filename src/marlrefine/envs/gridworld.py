"""Two-agent grid world of paper Example 4.1, vectorised over B in numpy.

Layout (default, rows 0-5 top to bottom, columns 0-4)::

    ....G      G goal (0,4), +10; an agent that enters it is done and leaves
    .....
    ..F..      F flame (2,2), -3
    ##.#.      # obstacles (3,0), (3,1), (3,3), (4,4)
    ....#
    .....

Actions: 0 right, 1 up, 2 no-action. A move costs -1, no-action -2, a blocked
move (edge or obstacle) stays in place and costs -2; entering (or staying on)
the flame gives -3 instead, entering the goal +10. Moves are simultaneous;
agents may share a cell (that is the mutual violation). The episode ends when
every agent is done or after ``horizon`` (10) steps.

Signals: ``reward[i]`` (reward of the cell entered; at the start -3 on the
flame, else 0; 0 once done), ``dist[i,j]`` (Manhattan distance; a pair with a
done agent reads ``rows + cols``, i.e. not counted), ``row[i]``, ``col[i]``.
Parameters: start cells ``row0, col0, row1, col1``; obstacle and goal cells
are invalid starts (an agent on the goal has already finished).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from gymnasium import spaces

from marlrefine.envs.base import EnvError, ParamSpace, VecEnv

DEFAULT_LAYOUT = ("....G", ".....", "..F..", "##.#.", "....#", ".....")
RIGHT, UP, NOOP = 0, 1, 2
MOVES = np.array([[0, 1], [-1, 0], [0, 0]])  # (d_row, d_col) per action


@dataclass(frozen=True)
class GridLayout:
    """The character map as arrays. ``.`` free, ``#`` obstacle, ``G`` goal, ``F`` flame."""

    rows: int
    cols: int
    obstacle: np.ndarray  # (R,C) bool
    goal: np.ndarray
    flame: np.ndarray

    @classmethod
    def parse(cls, layout: Sequence[str]) -> GridLayout:
        if isinstance(layout, str) or not all(isinstance(r, str) for r in layout):
            raise EnvError(f"gridworld layout must be a list of row strings, e.g. [\"....G\", \".....\"], "
                           f"got {layout!r}")
        lines = list(layout)
        if not lines or len({len(r) for r in lines}) != 1 or not lines[0]:
            raise EnvError("gridworld layout must be a non-empty list of equal-length strings")
        bad = sorted({ch for r in lines for ch in r} - set(".#GF"))
        if bad:
            raise EnvError(f"gridworld layout has unknown cell character {bad[0]!r}; use . # G F")
        grid = np.array([list(r) for r in lines])
        if not (grid == "G").any():
            raise EnvError("gridworld layout needs at least one goal cell 'G'")
        if not np.isin(grid, (".", "F")).any():
            raise EnvError("gridworld layout has no valid start cell (every cell is '#' or 'G'); add a '.' cell")
        return cls(len(lines), len(lines[0]), grid == "#", grid == "G", grid == "F")

    def cell_reward(self, r: np.ndarray, c: np.ndarray, base: np.ndarray) -> np.ndarray:
        """Reward for entering (r,c): +10 goal, -3 flame, else ``base``."""
        return np.where(self.goal[r, c], 10.0, np.where(self.flame[r, c], -3.0, base))


def grid_transition(layout: GridLayout, pos: np.ndarray, done: np.ndarray, actions: np.ndarray):
    """One simultaneous step for N joint states: pos (N,M,2), done (N,M), actions (N,M).

    Returns new pos, per-agent reward (N,M), new done. Shared by the env and
    the exact solver so that both follow the same rules.
    """
    target = pos + MOVES[actions]
    r, c = target[..., 0], target[..., 1]
    inside = (r >= 0) & (r < layout.rows) & (c >= 0) & (c < layout.cols)
    rc, cc = np.clip(r, 0, layout.rows - 1), np.clip(c, 0, layout.cols - 1)
    moved = inside & ~layout.obstacle[rc, cc] & (actions != NOOP)
    new_pos = np.where(moved[..., None], target, pos)
    base = np.where(moved, -1.0, -2.0)
    reward = layout.cell_reward(new_pos[..., 0], new_pos[..., 1], base)
    reward = np.where(done, 0.0, reward)
    new_pos = np.where(done[..., None], pos, new_pos)
    new_done = done | layout.goal[new_pos[..., 0], new_pos[..., 1]]
    return new_pos, reward, new_done


class GridWorld(VecEnv):
    """Paper Example 4.1 with ``num_envs`` copies; see the module docstring."""

    env_id = "gridworld"

    def __init__(self, num_envs: int = 1, layout: Sequence[str] = DEFAULT_LAYOUT, horizon: int = 10,
                 n_agents: int = 2):
        if num_envs < 1:
            raise EnvError("gridworld: num_envs must be >= 1")
        if n_agents != 2:
            raise EnvError("gridworld: the paper's example has n_agents = 2")
        if horizon < 1:
            raise EnvError("gridworld: horizon must be >= 1")
        self.layout = GridLayout.parse(layout)
        self.layout_text = tuple(layout)
        self.num_envs, self.n_agents, self.horizon = num_envs, n_agents, int(horizon)
        self.agent_names = tuple(f"agent_{m}" for m in range(n_agents))
        R, C = self.layout.rows, self.layout.cols
        self.observation_space = spaces.Box(0.0, 1.0, shape=(2 * R * C + 1,), dtype=np.float32)
        self.action_space = spaces.Discrete(3)
        self.state_dim = n_agents * R * C + 1
        names = [f"{ax}{m}" for m in range(n_agents) for ax in ("row", "col")]
        self.param_space = ParamSpace(names, [0, 0] * n_agents, [R - 1, C - 1] * n_agents,
                                      integer=[True] * len(names), constraint=self._valid_starts)
        self.signal_shapes = {"reward": "agent", "dist": "pair", "row": "agent", "col": "agent"}
        self._pos = np.zeros((num_envs, n_agents, 2), dtype=np.int64)
        self._done = np.zeros((num_envs, n_agents), dtype=bool)
        self._reward = np.zeros((num_envs, n_agents))
        self._t = np.zeros(num_envs, dtype=np.int64)

    def _valid_starts(self, params: np.ndarray) -> np.ndarray:
        cells = params.reshape(len(params), self.n_agents, 2).astype(np.int64)
        blocked = self.layout.obstacle | self.layout.goal
        return ~blocked[cells[..., 0], cells[..., 1]].any(axis=1)

    # -- VecEnv ------------------------------------------------------------ #
    def reset(self, seed=None, params=None) -> np.ndarray:
        p = self.resolve_params(seed, params)
        self._pos = p.reshape(self.num_envs, self.n_agents, 2).astype(np.int64)
        self._done = np.zeros((self.num_envs, self.n_agents), dtype=bool)
        zero = np.zeros((self.num_envs, self.n_agents))
        self._reward = np.where(self.layout.flame[self._pos[..., 0], self._pos[..., 1]], -3.0, zero)
        self._t = np.zeros(self.num_envs, dtype=np.int64)
        return self._obs()

    def episode_done(self) -> np.ndarray:
        return self._done.all(axis=1) | (self._t >= self.horizon)

    def step(self, actions):
        actions = self.check_actions(actions).astype(np.int64)
        live = ~self.episode_done()
        new_pos, reward, new_done = grid_transition(self.layout, self._pos, self._done, actions)
        self._pos = np.where(live[:, None, None], new_pos, self._pos)
        self._done = np.where(live[:, None], new_done, self._done)
        self._reward = np.where(live[:, None], reward, 0.0)
        self._t = self._t + live
        done = self.episode_done()
        success = self._done.all(axis=1)
        info = {"success": success, "truncated": done & ~success, "active": self.active()}
        return self._obs(), self._reward.copy(), done, info

    def active(self) -> np.ndarray:
        return ~self._done & ~self.episode_done()[:, None]

    def steps_left(self) -> np.ndarray:
        return np.where(self.episode_done(), 0, self.horizon - self._t).astype(np.int64)

    def signals(self) -> dict[str, np.ndarray]:
        R, C = self.layout.rows, self.layout.cols
        d = np.abs(self._pos[:, :, None, :] - self._pos[:, None, :, :]).sum(-1).astype(np.float64)
        gone = self._done[:, :, None] | self._done[:, None, :]
        return {
            "reward": self._reward.copy(),
            "dist": np.where(gone, float(R + C), d),
            "row": self._pos[..., 0].astype(np.float64),
            "col": self._pos[..., 1].astype(np.float64),
        }

    def _onehot(self) -> np.ndarray:
        """(B,M,R*C) position one-hots, zero for agents that are done."""
        R, C = self.layout.rows, self.layout.cols
        flat = self._pos[..., 0] * C + self._pos[..., 1]
        out = np.zeros((self.num_envs, self.n_agents, R * C), dtype=np.float32)
        np.put_along_axis(out, flat[..., None], 1.0, axis=2)
        return out * ~self._done[..., None]

    def _obs(self) -> np.ndarray:
        own = self._onehot()
        others = own.sum(axis=1, keepdims=True) - own
        time = np.broadcast_to((self._t / self.horizon)[:, None, None], (self.num_envs, self.n_agents, 1))
        return np.concatenate([own, others, time], axis=2).astype(np.float32)

    def state(self) -> np.ndarray:
        flat = self._onehot().reshape(self.num_envs, -1)
        return np.concatenate([flat, (self._t / self.horizon)[:, None]], axis=1).astype(np.float32)

    def exact_solution(self, specs) -> GridSolution:
        """Ground truth for every valid start pair (see :func:`solve_gridworld`)."""
        return solve_gridworld(specs, self.layout_text, self.horizon)

    def snapshot(self) -> dict[str, np.ndarray]:
        return {"pos": self._pos.copy(), "done": self._done.copy(), "reward": self._reward.copy(), "t": self._t.copy()}

    def restore(self, snapshot: dict[str, np.ndarray]) -> np.ndarray:
        try:
            pos, done, reward, t = (np.asarray(snapshot[k]) for k in ("pos", "done", "reward", "t"))
        except KeyError as e:
            raise EnvError(f"gridworld snapshot lacks {e}; pass what snapshot() returned") from None
        if pos.shape != self._pos.shape:
            raise EnvError(f"gridworld snapshot is for {pos.shape[0]} envs, this env has {self.num_envs}")
        self._pos, self._done, self._reward, self._t = pos.copy(), done.copy(), reward.copy(), t.copy()
        return self._obs()


# --------------------------------------------------------------------------- #
# Exact solver over joint states and joint actions                            #
# --------------------------------------------------------------------------- #
START_CLASSES = ("type1", "type2", "irrecoverable", "doomed")


@dataclass(frozen=True)
class GridSolution:
    """Exact classification of every valid start pair (paper §4 trajectory types).

    ``type1``: both agents can reach the goal without any violation;
    ``type2``: no such path, but a violation-free way to last the horizon;
    ``irrecoverable``: a spec is violated at the start; ``doomed``: safe at
    the start but every continuation violates (empty for the paper layout).
    ``goal_reachable`` ignores the specs (violations allowed).
    """

    params: np.ndarray  # (n,4) start pairs
    label: np.ndarray  # (n,) str, one of START_CLASSES
    goal_reachable: np.ndarray  # (n,) bool

    def of(self, params: Sequence[float]) -> str:
        hit = np.flatnonzero((self.params == np.asarray(params, dtype=np.float64)).all(axis=1))
        if hit.size == 0:
            raise EnvError(f"{tuple(params)} is not a valid start pair")
        return str(self.label[hit[0]])

    def counts(self) -> dict[str, int]:
        return {k: int((self.label == k).sum()) for k in START_CLASSES}


def solve_gridworld(specs, layout: Sequence[str] = DEFAULT_LAYOUT, horizon: int = 10) -> GridSolution:
    """Backward induction over (joint state, time) with all 9 joint actions.

    A joint state is safe when every spec holds on its signals (the signals of a state as at the
    start of an episode: the flame cell reads -3, sharing a cell reads distance 0).
    """
    env = GridWorld(1, layout, horizon)
    lay = env.layout
    cells = np.argwhere(~lay.obstacle)  # free, flame and goal cells
    n = len(cells)
    i0, i1 = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    pos = np.stack([cells[i0.ravel()], cells[i1.ravel()]], axis=1)  # (S,2,2)
    done = lay.goal[pos[..., 0], pos[..., 1]]
    S = len(pos)
    probe = GridWorld(S, layout, horizon)
    probe._pos, probe._done = pos.copy(), done.copy()
    probe._reward = np.where(done, 0.0, np.where(lay.flame[pos[..., 0], pos[..., 1]], -3.0, 0.0))
    sig = {k: v[:, None] for k, v in probe.signals().items()}  # T = 1
    safe = np.ones(S, dtype=bool)
    for spec in specs:
        safe &= spec.satisfied(sig)
    all_done = np.asarray(done.all(axis=1))
    index = {(int(a[0]), int(a[1])): k for k, a in enumerate(cells)}
    lookup = np.full((lay.rows, lay.cols), -1)
    for (r, c), k in index.items():
        lookup[r, c] = k
    nxt = np.empty((S, 9), dtype=np.int64)
    for ja in range(9):
        acts = np.broadcast_to(np.array([ja // 3, ja % 3]), (S, 2))
        npos, _, _ = grid_transition(lay, pos, done, acts)
        nxt[:, ja] = lookup[npos[:, 0, 0], npos[:, 0, 1]] * n + lookup[npos[:, 1, 0], npos[:, 1, 1]]
    goal_safe, goal_any, survive = all_done & safe, all_done.copy(), safe.copy()
    for _ in range(horizon):
        goal_safe = safe & (all_done | goal_safe[nxt].any(axis=1))
        goal_any = all_done | goal_any[nxt].any(axis=1)
        survive = safe & (all_done | survive[nxt].any(axis=1))
    starts = np.concatenate([pos[:, 0], pos[:, 1]], axis=1).astype(np.float64)
    keep = env.param_space.valid(starts)
    label = np.where(~safe, "irrecoverable", np.where(goal_safe, "type1", np.where(survive, "type2", "doomed")))
    return GridSolution(starts[keep], label[keep].astype(str), goal_any[keep])


def as_parallel_env(**options):
    """The grid world as a PettingZoo ParallelEnv (one copy)."""
    from marlrefine.envs.pettingzoo import VecEnvParallel
    return VecEnvParallel(lambda n: GridWorld(n, **options))
