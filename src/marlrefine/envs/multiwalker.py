"""Multiwalker (PettingZoo SISL, Box2D): two bipedal walkers carrying a package (paper §5, Table 1).

Built on :class:`~marlrefine.envs.pettingzoo.ParallelEnvVec` over the current
``pettingzoo.sisl.multiwalker_v9`` with 2 walkers and observation noise off
(``position_noise = angle_noise = 0``), PettingZoo's rewards (shared, forward
progress of the package, -100 when a walker falls or the package drops) and
``max_cycles = horizon``. ``terminate_reward`` (-100, PettingZoo's default) and ``fall_reward``
(-10) are PettingZoo's penalties for a fall that ends the episode and for a fallen walker.

Uncertain parameters (6): ``hull_angle0, vx0, vy0, hull_angle1, vx1, vy1``. The
paper's table gives hull angle (0, 2π) and velocities (-1, 1). An initial tilt of
more than about half a radian puts a leg or the hull into the ground before the
policy acts, so the full circle would mostly test the physics, not the policy;
we use ``hull_angle ∈ (-0.5, 0.5)`` rad (the range PettingZoo's own observation
table calls normal) and ``vx, vy ∈ (-1, 1)`` m/s, all env options
(``angle_bound``, ``speed_bound``). Setting a tilt rotates the whole walker — hull
and the four leg segments — about the hull centre; the velocity is given to every
body of the walker; then the first observation (lidar, neighbours, package) is
recomputed and the reward shaping baseline reset, so the first reward does not
carry the edit. ``n_workers`` shards the copies over processes (same results for any value).

Signals: ``hull_angle[i]`` (rad), ``gap[i,j]`` (horizontal clearance between the
hull polygons, |x_i - x_j| - 64/30 m; ≤ 0 means the hulls overlap, i.e. collide),
``package_angle`` (rad), ``package_height`` (m above the start height, negative
when it sinks), ``package_x`` (m carried forward since the start) and ``fallen`` (1 once a
walker touched the ground with its hull or the package the ground, PettingZoo's own failure test). ``info["success"]``: no
fall and the package moved at least ``success_distance`` (default 3 m) forward.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from marlrefine.envs.base import EnvError, ParamSpace
from marlrefine.envs.pettingzoo import ParallelEnvVec

HORIZON = 500
N_WALKERS = 2
HULL_LENGTH = 64 / 30.0  # HULL_POLY spans x = -30 .. +34 at SCALE 30
PARAM_NAMES = ("hull_angle0", "vx0", "vy0", "hull_angle1", "vx1", "vy1")


def _base(env) -> Any:
    """The MultiWalkerEnv under PettingZoo's parallel wrapper (or under :class:`DirectMultiwalker`)."""
    return env.unwrapped.env


class DirectMultiwalker:
    """``multiwalker_v9.parallel_env`` without its wrapper layers: the same ParallelEnv calls
    (reset, step, agents, spaces, render, close, unwrapped) made straight on PettingZoo's
    ``raw_env`` and its ``MultiWalkerEnv``.

    PettingZoo's parallel env steps through ``aec_to_parallel``, the order-enforcing and
    clip-out-of-bounds wrappers. Together they took 30 % of a training iteration, against
    47 % for the Box2D step itself (BENCHMARKS.md). This class makes the same calls in the
    same order: each walker's action, clipped to the box and cast to float32, goes to
    ``MultiWalkerEnv.step(action, i, is_last)``. The rewards are ``get_last_rewards()`` and the
    terminations ``get_last_dones()``, all of them True at ``max_cycles``, and the observations
    are ``observe(i)``. The trajectories are therefore identical (a test compares them with
    the wrapped env step by step). Multiwalker ends the episode for every walker together:
    ``terminate_on_fall`` with ``remove_on_fall = False``, as we build it.
    """

    metadata = {"name": "multiwalker_v9_direct", "is_parallelizable": True}

    def __init__(self, **kwargs):
        from pettingzoo.sisl.multiwalker.multiwalker import raw_env

        self._raw = raw_env(**kwargs)
        self.possible_agents = list(self._raw.possible_agents)
        self.agents: list[str] = []
        self.render_mode = self._raw.render_mode
        space = self._raw.action_space(self.possible_agents[0])
        self._low, self._high = space.low, space.high

    @property
    def unwrapped(self):
        return self._raw

    def observation_space(self, agent):
        return self._raw.observation_space(agent)

    def action_space(self, agent):
        return self._raw.action_space(agent)

    def reset(self, seed=None, options=None):
        self._raw.reset(seed=seed, options=options)
        self.agents = self.possible_agents[:]
        base = self._raw.env
        return {a: base.observe(i) for i, a in enumerate(self.agents)}, {a: {} for a in self.agents}

    def step(self, actions):
        base = self._raw.env
        n = len(self.agents)
        for i, agent in enumerate(self.agents):
            act = np.asarray(actions[agent], dtype=np.float32)
            base.step(np.clip(act, self._low, self._high), i, i == n - 1)
        rewards = {a: base.last_rewards[i] for i, a in enumerate(self.agents)}
        over = base.frames >= base.max_cycles
        terminations = {a: bool(over or base.last_dones[i]) for i, a in enumerate(self.agents)}
        observations = {a: base.observe(i) for i, a in enumerate(self.agents)}
        truncations = {a: False for a in self.agents}
        infos = {a: {} for a in self.agents}
        self.agents = [a for a in self.agents if not terminations[a]]
        return observations, rewards, terminations, truncations, infos

    def render(self):
        return self._raw.render()

    def state(self):
        return self._raw.state()

    def close(self):
        self._raw.close()


def tilt_walker(walker, angle: float, vx: float, vy: float) -> None:
    """Rotate every body of ``walker`` by ``angle`` about the hull centre and give them velocity (vx, vy)."""
    pivot = walker.hull.position
    px, py = float(pivot[0]), float(pivot[1])
    c, s = math.cos(angle), math.sin(angle)
    for body in [walker.hull, *walker.legs]:
        x, y = float(body.position[0]) - px, float(body.position[1]) - py
        body.position = (px + c * x - s * y, py + s * x + c * y)
        body.angle = body.angle + angle
        body.linearVelocity = (vx, vy)
        body.awake = True


class Multiwalker(ParallelEnvVec):
    env_id = "multiwalker"

    def __init__(self, num_envs: int = 1, horizon: int = HORIZON, angle_bound: float = 0.5,
                 speed_bound: float = 1.0, success_distance: float = 3.0, render_mode: str | None = None,
                 n_workers: int = 1, terminate_reward: float = -100.0, fall_reward: float = -10.0):
        if not 0 < angle_bound <= math.pi or not speed_bound > 0:
            raise EnvError("multiwalker: need 0 < angle_bound <= pi and speed_bound > 0")
        self.success_distance = float(success_distance)

        def make():
            return DirectMultiwalker(n_walkers=N_WALKERS, position_noise=0.0, angle_noise=0.0, max_cycles=horizon,
                                     remove_on_fall=False, render_mode=render_mode,
                                     terminate_reward=terminate_reward, fall_reward=fall_reward)

        a, v = float(angle_bound), float(speed_bound)
        space = ParamSpace(PARAM_NAMES, [-a, -v, -v] * N_WALKERS, [a, v, v] * N_WALKERS)
        shapes = {"hull_angle": "agent", "gap": "pair", "package_angle": "global", "package_height": "global",
                  "package_x": "global", "fallen": "global"}
        super().__init__(make, num_envs, space, horizon, signals=self._walker_signals, signal_shapes=shapes,
                         set_params=self._set_start, success=self._carried, env_id="multiwalker",
                         n_workers=n_workers)

    @staticmethod
    def _set_start(env, params: np.ndarray) -> dict:
        base = _base(env)
        for i, walker in enumerate(base.walkers):
            tilt_walker(walker, *(float(x) for x in params[3 * i: 3 * i + 3]))
        base.package_start = (float(base.package.position[0]), float(base.package.position[1]))
        _, _, obs = base.scroll_subroutine()  # lidar, neighbours and shaping from the edited bodies
        base.last_obs = obs
        return {a: np.asarray(obs[m], np.float32) for m, a in enumerate(env.possible_agents)}

    @staticmethod
    def _walker_signals(env) -> dict[str, Any]:
        base = _base(env)
        hulls = [w.hull for w in base.walkers]  # remove_on_fall=False keeps fallen walkers' bodies
        angle = np.array([h.angle for h in hulls])
        x = np.array([h.position[0] for h in hulls])
        gap = np.abs(x[:, None] - x[None, :]) - HULL_LENGTH
        np.fill_diagonal(gap, 1e3)
        start = getattr(base, "package_start", (0.0, float(base.package.position[1])))
        fallen = bool(base.game_over or base.fallen_walkers.any())
        return {"hull_angle": angle, "gap": gap, "package_angle": float(base.package.angle),
                "package_height": float(base.package.position[1]) - start[1],
                "package_x": float(base.package.position[0]) - start[0], "fallen": float(fallen)}

    def task_measures(self, signals, lengths) -> dict[str, np.ndarray]:
        """How far each episode carried the package (m, at its last state) and whether it ended in
        a fall (a walker's hull or the package touched the ground: 1, else 0)."""
        last = np.arange(len(lengths)), lengths
        return {"package_distance_m": signals["package_x"][last], "fell": signals["fallen"][last]}

    def _carried(self, env, by_horizon: bool) -> bool:
        base = _base(env)
        start = getattr(base, "package_start", (0.0, 0.0))
        fallen = bool(base.game_over or base.fallen_walkers.any())
        return not fallen and float(base.package.position[0]) - start[0] >= self.success_distance


def as_parallel_env(**options):
    """One copy as a PettingZoo ParallelEnv with the parameters as reset options."""
    from marlrefine.envs.pettingzoo import VecEnvParallel
    return VecEnvParallel(lambda n: Multiwalker(n, **options))
