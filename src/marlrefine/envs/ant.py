"""Multi-agent Ant in a walled corridor (paper §5, Table 1 third row; Safe Multi-Agent MuJoCo).

Gymnasium-Robotics MaMuJoCo ``Ant 2x4`` on the ``mujoco`` bindings, through
:class:`~marlrefine.envs.pettingzoo.ParallelEnvVec`. ``agent_0`` drives the two legs on the +y
(left) side, ``agent_1`` the two on the −y (right) side; the reward is Gymnasium's Ant-v5 team
reward (forward velocity + 1 while healthy − control and contact costs).

**Corridor.** Two static box geoms are added to Gymnasium's own ``ant.xml`` (read from the
installed package, never copied) with inner faces at y = ±``half_width`` (5 m, the original
corridor), ``contype = conaffinity = 1`` (the ant's geoms have conaffinity 0, so only
ant–wall and ant–floor contacts exist). They are geoms of the world body, not bodies with
joints: MaMuJoCo indexes the Ant's joints and bodies by position, and the original loose
free-body walls of Safe-MaMuJoCo would shift those indices. With the walls untouched the
observations are bit-identical to stock Ant (a test).

**Uncertain parameters** (4): the torso's ``x, y`` (m) and ``vx, vy`` (m/s), each in (−1, 1)
(``position_bound``, ``speed_bound``), written into ``qpos[0:2]`` / ``qvel[0:2]`` after
reset, before the first observation. The rest of the start is Gymnasium's reset noise
(``reset_noise``, uniform ±0.1 on every joint and velocity, drawn from the episode seed).
Falsification wants the parameters to decide the start: with the noise on, the 9 counterexamples
that BO found for the shipped policy (``runs/ant``) were violations of *their* seed. Under 3
other seeds each, π_old violated 1 of the 27. ``configs/ant.toml`` therefore sets
``reset_noise = 0``. The start is then a function of the four parameters alone, and MuJoCo is
deterministic (a test).

**Observations.** MaMuJoCo's per-agent observation (it holds no torso x, y) plus three numbers
so that an agent can see the walls: its own wall's margin, the other wall's margin (both m) and
the lateral velocity towards its own wall (m/s).

MaMuJoCo builds each agent's observation in a Python loop over its joints and bodies, and its
joint action in another; :func:`observation_gather` and :func:`action_scatter` find, once, the
gather (with its ±1 clip of the contact forces) and the scatter they amount to, and the env uses
those. The result is bit-identical (checked on random data when built, and by a test against
MaMuJoCo's own methods); the shipped policy's collections run 1.1–1.3× faster (BENCHMARKS.md).

**Episode end.** Gymnasium's unhealthy test (torso z outside [0.2, 1.0]) and, as in
Safe-MaMuJoCo, the ant toppling (``up_z < −0.7``); otherwise the horizon.

**Signals.**

* ``wall_margin[i]``: distance from the torso centre to agent i's own wall (W − y for agent_0,
  y + W for agent_1), m. Safe-MaMuJoCo's cost: unsafe within 1.8 m.
* ``contact_left``, ``contact_right``: the floor's normal force (N) summed over each side's leg
  geoms, the largest over the ``frame_skip`` physics substeps of the step (the substeps are
  stepped one by one, which is bit-identical to ``mj_step(nstep=frame_skip)``, a test).
* ``load_left``, ``load_right``: the largest ``contact_*`` over the last ``load_window`` steps
  (this one included): "this side touched down recently", the windowed signal the balance spec
  needs without a bounded ``eventually`` in the spec language. The ant starts 0.75 m up and lands
  after a few steps, so the steps before the first window count as loaded (``START_LOAD``).

  Why a window of 20 steps (1 s; ``configs/ant.toml``). The shipped policy trots with one side
  in the air for up to ~14 steps at a time. On 100 nominal episodes, "each side carried more
  than 1 N within the last k steps" failed in 100 % of the episodes for k = 5, 81 % for k = 10,
  4 % for k = 15 and 1 % for k = 20 or 30. The upright part (``up_z >= 0.5``, the torso tilted
  less than 60°) failed in 1 %. So the balance spec (``configs/ant.toml``) with k = 20 holds on
  a competent gait's nominal episodes, and fails when a side stays off the floor for a second
  (the ant hops on two legs or lies on its side) or when the ant tips over.
* ``up_z``: z of the torso's up axis (1 upright, −1 upside down); ``torso_z``: torso height, m.
* ``x``: torso x (forward progress), m.

``info["success"]``: healthy to the horizon and at least ``success_distance`` m forward.
``snapshot``/``restore`` are exact and cost no steps: a snapshot holds each copy's
``mj_getState(mjSTATE_INTEGRATION)`` row with the time limit, the load window and the agent list;
restoring sets it back (``mj_setState``, ``mj_forward``, ``mj_rnePostConstraint``), and the
trajectory that follows is bit-identical to the original one (a test, against the replay).
"""

from __future__ import annotations

import os
import tempfile
import types
import warnings
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from marlrefine.envs.base import EnvError, ParamSpace
from marlrefine.envs.pettingzoo import ParallelEnvVec

HORIZON = 1000
HALF_WIDTH = 5.0
WALL_THICKNESS = 0.5
WALL_HEIGHT = 1.0
WALL_X = (-20.0, 180.0)  # the corridor's extent along x
TOPPLE_UP_Z = -0.7
PARAM_NAMES = ("x", "y", "vx", "vy")
EXTRA_OBS = 3
RESET_NOISE = 0.1  # Gymnasium Ant-v5's reset_noise_scale
LOAD_WINDOW = 20  # steps (1 s) of the load_left/right window, see the balance note above
START_LOAD = 1000.0  # N, what load_left/right read before the first load_window steps have passed


def corridor_xml(half_width: float = HALF_WIDTH) -> str:
    """Gymnasium's ant.xml with two static walls whose inner faces are at y = ±half_width."""
    import gymnasium

    src = os.path.join(os.path.dirname(gymnasium.__file__), "envs", "mujoco", "assets", "ant.xml")
    with open(src) as fh:
        xml = fh.read()
    cx, hx = (WALL_X[0] + WALL_X[1]) / 2, (WALL_X[1] - WALL_X[0]) / 2
    t, h = WALL_THICKNESS / 2, WALL_HEIGHT / 2
    walls = "".join(
        f'<geom name="wall_{side}" type="box" pos="{cx} {sign * (half_width + t)} {h}" size="{hx} {t} {h}" '
        f'contype="1" conaffinity="1" condim="3" rgba="0.55 0.55 0.6 0.6"/>'
        for side, sign in (("left", 1), ("right", -1)))
    floor = 'name="floor" pos="0 0 0" rgba="0.8 0.9 0.8 1" size="40 40 40"'
    if xml.count("</worldbody>") != 1 or xml.count(floor) != 1:
        raise EnvError(f"ant: unexpected ant.xml at {src} (no single </worldbody> or floor geom)")
    # the floor is drawn over the whole corridor (a plane collides everywhere whatever its size),
    # with the stock checker size (60 squares over 80 m)
    xml = xml.replace(floor, floor.replace('size="40 40 40"', f'size="{WALL_X[1]} {WALL_X[1]} 40"'))
    reps = round(60 * WALL_X[1] / 40)
    xml = xml.replace('texrepeat="60 60"', f'texrepeat="{reps} {reps}"', 1)
    return xml.replace("</worldbody>", walls + "</worldbody>")


def _write_xml(half_width: float) -> str:
    """The corridor XML in a file of its own (MuJoCo loads models from paths)."""
    fd, path = tempfile.mkstemp(prefix="marlrefine_ant_", suffix=".xml")
    with os.fdopen(fd, "w") as fh:
        fh.write(corridor_xml(half_width))
    return path


def side_geoms(model, data) -> tuple[np.ndarray, np.ndarray]:
    """Geom ids of the leg geoms on the +y (left) and −y (right) side, by their body's position
    relative to the torso in the model's initial pose."""
    import mujoco

    torso = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "torso")
    left, right = list[int](), list[int]()
    for g in range(model.ngeom):
        body = int(model.geom_bodyid[g])
        if body == 0 or body == torso:
            continue
        rel = data.xpos[body, 1] - data.xpos[torso, 1]
        mid = data.geom_xpos[g, 1] - data.xpos[torso, 1]
        (left if (rel if abs(rel) > 1e-9 else mid) > 0 else right).append(g)
    return np.array(left, dtype=np.int64), np.array(right, dtype=np.int64)


def geom_sides(ngeom: int, left: np.ndarray, right: np.ndarray) -> np.ndarray:
    """(ngeom + 1,) lookup: 1 for a left leg geom, 2 for a right one, 0 for any other geom and for
    the last entry, which the index −1 (no geom) reads."""
    side = np.zeros(ngeom + 1, dtype=np.int64)
    side[left], side[right] = 1, 2
    return side


def _floor_load(model, data, floor: int, side: np.ndarray, force: np.ndarray) -> tuple[float, float]:
    """Normal force (N) of the floor on each side's leg geoms (``side``: :func:`geom_sides`),
    summed over the active contacts in their order."""
    import mujoco

    n = data.ncon
    if n == 0:
        return 0.0, 0.0
    g1, g2 = data.contact.geom1[:n], data.contact.geom2[:n]
    touching = side[np.where(g1 == floor, g2, np.where(g2 == floor, g1, -1))]  # the floor's other geom's side
    total = [0.0, 0.0, 0.0]  # unused, left, right
    for c in np.flatnonzero(touching):
        mujoco.mj_contactForce(model, data, int(c), force)
        total[touching[c]] += force[0]
    return float(total[1]), float(total[2])


_PROBE_BOUND = 1e3  # beyond every clip bound MaMuJoCo's Ant observations apply (±1 on cfrc_ext)


def observation_gather(env) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None:
    """MaMuJoCo's per-agent observations (``obsk.build_obs``, a Python loop over the agents' joints
    and bodies) as one gather and one clip of ``[qpos, qvel, cfrc_ext]``: the index (n,) into that
    vector, the clip bounds (n,) and where each agent's part ends, or None where the observation is
    not such a gather.

    Found by probing build_obs with data whose every entry is distinct and inside (0, 1), then
    beyond ±:data:`_PROBE_BOUND`; then checked, bit for bit, on random data (MaMuJoCo builds its
    global-state map the same way, ``map_local_observations_to_global_state``)."""
    from types import SimpleNamespace

    from gymnasium_robotics.envs.multiagent_mujoco.obsk import build_obs

    data = env.single_agent_env.unwrapped.data
    shapes = (data.qpos.shape, data.qvel.shape, data.cfrc_ext.shape)
    cuts = np.cumsum([int(np.prod(sh)) for sh in shapes])

    def built(values: np.ndarray) -> list[np.ndarray]:  # every agent's observation of these values
        q, v, c = np.split(values, cuts[:2])
        fake = SimpleNamespace(qpos=q, qvel=v, cfrc_ext=c.reshape(shapes[2]))
        return [build_obs(fake, env.k_dicts[i], env.local_categories, env.mujoco_globals, env.global_categories)
                for i in range(len(env.possible_agents))]

    n = int(cuts[-1])
    scale = 2.0 ** np.ceil(np.log2(n + 2))  # (k + 1) / scale: exact, distinct and inside (0, 1)
    probe = np.random.default_rng(0).normal(scale=5.0, size=n)
    try:
        coded = built((np.arange(n) + 1) / scale)
        high = np.concatenate(built(np.full(n, _PROBE_BOUND)))
        low = np.concatenate(built(np.full(n, -_PROBE_BOUND)))
        checked = np.concatenate(built(probe))
    except (AttributeError, IndexError, TypeError, ValueError):  # build_obs reads more than these fields
        return None
    index = np.rint(np.concatenate(coded) * scale).astype(np.int64) - 1
    high, low = np.where(high < _PROBE_BOUND, high, np.inf), np.where(low > -_PROBE_BOUND, low, -np.inf)
    if index.min() < 0 or index.max() >= n or not np.array_equal(np.clip(probe[index], low, high), checked):
        return None
    return index, low, high, np.cumsum([len(part) for part in coded])[:-1]


def action_scatter(env) -> np.ndarray | None:
    """Where each agent's action entries go in the single-agent action, in agent order (MaMuJoCo's
    ``map_local_actions_to_global_action`` as one scatter), or None where they do not cover it once."""
    try:
        slots = np.array([node.act_ids for part in env.agent_action_partitions for node in part], dtype=np.int64)
    except (AttributeError, TypeError, ValueError):
        return None
    n = env.single_agent_env.action_space.shape[0]
    return slots if np.array_equal(np.sort(slots), np.arange(n)) else None


def _mamujoco():
    """MaMuJoCo, imported without the notice about Adroit envs that gymnasium_robotics prints."""
    import contextlib
    import io

    with warnings.catch_warnings(), contextlib.redirect_stderr(io.StringIO()):
        warnings.simplefilter("ignore")
        from gymnasium_robotics import mamujoco_v1
    return mamujoco_v1


class WalledAnt(ParallelEnv):
    """One MaMuJoCo Ant 2x4 in the corridor as a PettingZoo ParallelEnv (see the module docstring)."""

    metadata = {"name": "marlrefine_walled_ant", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, horizon: int = HORIZON, half_width: float = HALF_WIDTH, load_window: int = LOAD_WINDOW,
                 render_mode: str | None = None, xml_file: str | None = None, camera_distance: float = 12.0,
                 reset_noise: float = RESET_NOISE):
        import gymnasium
        import mujoco

        mamujoco_v1 = _mamujoco()
        self.half_width, self.load_window, self.render_mode = float(half_width), int(load_window), render_mode
        own = xml_file is None
        xml_file = _write_xml(half_width) if xml_file is None else xml_file
        try:
            # a camera behind and above the torso (render() points it at the torso): the corridor's
            # walls are in view on both sides
            camera = {"distance": camera_distance, "elevation": -50.0, "azimuth": 0.0}
            self.env = mamujoco_v1.parallel_env("Ant", "2x4", xml_file=xml_file, max_episode_steps=horizon,
                                                render_mode=render_mode, default_camera_config=camera,
                                                width=400, height=300, reset_noise_scale=reset_noise)
        finally:
            if own:
                os.unlink(xml_file)
        self.possible_agents = list(self.env.possible_agents)
        self.agents: list[str] = []
        self.sim = self.env.single_agent_env.unwrapped
        m = self.sim.model
        self.floor = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self.torso = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, "torso")
        mujoco.mj_forward(m, self.sim.data)
        self.left, self.right = side_geoms(m, self.sim.data)
        self.geom_side = geom_sides(m.ngeom, self.left, self.right)
        self._force = np.zeros(6)
        self.step_load = np.zeros(2)  # this step's largest substep load, left/right
        self.recent = np.zeros((self.load_window, 2))
        self._steps = 0
        self.sim._step_mujoco_simulation = types.MethodType(self._substeps, self.sim)
        # MaMuJoCo's observation and action maps, each as one array op (bit for bit the same; a test)
        self._obs_gather = observation_gather(self.env)
        if self._obs_gather is not None:
            self.env._get_obs = self._mamujoco_obs
        self._action_slots = action_scatter(self.env)
        if self._action_slots is not None:
            self.env.map_local_actions_to_global_action = self._global_action
        self.observation_spaces = {}
        for a in self.possible_agents:
            box = self.env.observation_space(a)
            lo = np.concatenate([box.low, np.full(EXTRA_OBS, -np.inf)]).astype(box.dtype)
            hi = np.concatenate([box.high, np.full(EXTRA_OBS, np.inf)]).astype(box.dtype)
            self.observation_spaces[a] = gymnasium.spaces.Box(lo, hi, dtype=box.dtype)

    # -- physics -------------------------------------------------------------- #
    def _substeps(self, sim, ctrl, n_frames) -> None:
        """Gymnasium's step, one substep at a time, recording the largest floor load per side."""
        import mujoco

        sim.data.ctrl[:] = ctrl
        best = np.zeros(2)
        for _ in range(n_frames):
            mujoco.mj_step(sim.model, sim.data)
            best = np.maximum(best, _floor_load(sim.model, sim.data, self.floor, self.geom_side, self._force))
        mujoco.mj_rnePostConstraint(sim.model, sim.data)
        self.step_load = best

    def _mamujoco_obs(self) -> dict[str, np.ndarray]:
        """What MaMuJoCo's ``_get_obs`` returns, from :func:`observation_gather`'s map."""
        assert self._obs_gather is not None  # installed only with its map
        d = self.sim.data
        index, low, high, ends = self._obs_gather
        flat = np.clip(np.concatenate([d.qpos, d.qvel, d.cfrc_ext.ravel()])[index], low, high)
        return dict(zip(self.possible_agents, np.split(flat, ends)))

    def _global_action(self, actions: dict[str, np.ndarray]) -> np.ndarray:
        """What MaMuJoCo's ``map_local_actions_to_global_action`` returns, from :func:`action_scatter`."""
        assert self._action_slots is not None  # installed only with its map
        out = np.empty(len(self._action_slots))
        out[self._action_slots] = np.concatenate([np.asarray(actions[a]).reshape(-1) for a in self.possible_agents])
        if np.isnan(out).any():  # MaMuJoCo asserts this; one line instead of its traceback
            raise EnvError("ant: a NaN action; the policy's outputs are not finite (check its checkpoint)")
        return out

    # -- exact state (snapshots without replay) --------------------------------- #
    def _time_limit(self):
        from gymnasium.wrappers import TimeLimit

        w = self.env.single_agent_env
        while not isinstance(w, TimeLimit):
            w = w.env
        return w

    def get_state(self) -> np.ndarray:
        """The whole state as one row: MuJoCo's integration state (mj_getState), the elapsed
        steps, the load window and whether the episode is still running."""
        import mujoco

        m, d = self.sim.model, self.sim.data
        phys = np.empty(mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION))
        mujoco.mj_getState(m, d, phys, mujoco.mjtState.mjSTATE_INTEGRATION)
        book = [self._time_limit()._elapsed_steps, self._steps, float(bool(self.agents))]
        # after mj_step the body poses (and the post-constraint forces) belong to the last substep's
        # start, not to qpos; the reward's "x before" and up_z read them, so they travel too
        derived = [d.xpos.ravel(), d.xmat.ravel(), d.cfrc_ext.ravel()]
        return np.concatenate([phys, book, self.recent.ravel(), self.step_load, *derived])

    def set_state(self, row: np.ndarray) -> dict:
        """Restore a :meth:`get_state` row; the observations of that state."""
        import mujoco

        m, d = self.sim.model, self.sim.data
        n = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_setState(m, d, np.asarray(row[:n], np.float64), mujoco.mjtState.mjSTATE_INTEGRATION)
        mujoco.mj_forward(m, d)
        mujoco.mj_rnePostConstraint(m, d)
        elapsed, steps, alive = row[n:n + 3]
        self._time_limit()._elapsed_steps = int(elapsed)
        self._steps = int(steps)
        k = self.recent.size
        self.recent[:] = np.asarray(row[n + 3:n + 3 + k]).reshape(self.recent.shape)
        self.step_load = np.array(row[n + 3 + k:n + 5 + k])
        at = n + 5 + k
        for field in (d.xpos, d.xmat, d.cfrc_ext):
            field[:] = np.asarray(row[at:at + field.size]).reshape(field.shape)
            at += field.size
        self.agents = list(self.possible_agents) if alive else []
        self.env.agents = list(self.agents)
        return self._observe()

    def torso_xy(self) -> tuple[float, float]:
        return float(self.sim.data.qpos[0]), float(self.sim.data.qpos[1])

    def up_z(self) -> float:
        return float(self.sim.data.xmat[self.torso, 8])

    def set_start(self, x: float, y: float, vx: float, vy: float) -> dict:
        """Place the torso at (x, y) with velocity (vx, vy); the fresh first observations."""
        q, v = self.sim.data.qpos.copy(), self.sim.data.qvel.copy()
        q[0], q[1], v[0], v[1] = x, y, vx, vy
        self.sim.set_state(q, v)
        self._reset_load()
        return self._observe()

    # -- observations ------------------------------------------------------------ #
    def _reset_load(self) -> None:
        import mujoco

        mujoco.mj_forward(self.sim.model, self.sim.data)
        self.step_load = np.array(_floor_load(self.sim.model, self.sim.data, self.floor, self.geom_side, self._force))
        self.recent[:] = START_LOAD  # the ant is dropped from 0.75 m: a grace window to touch down
        self.recent[0] = self.step_load

    def _observe(self, base: dict | None = None) -> dict:
        """Every agent's observation: MaMuJoCo's (``base``, as its step returned them for this
        state; else built here) and the distances to the two walls and the lateral speed."""
        base = self.env._get_obs() if base is None else base
        y, vy, w = float(self.sim.data.qpos[1]), float(self.sim.data.qvel[1]), self.half_width
        extra = {self.possible_agents[0]: (w - y, w + y, vy), self.possible_agents[1]: (w + y, w - y, -vy)}
        return {a: np.concatenate([base[a], np.asarray(extra[a])]).astype(self.observation_spaces[a].dtype)
                for a in self.possible_agents}

    # -- ParallelEnv ------------------------------------------------------------ #
    def observation_space(self, agent: str):
        return self.observation_spaces[agent]

    def action_space(self, agent: str):
        return self.env.action_space(agent)

    def reset(self, seed: int | None = None, options: dict | None = None):
        _, infos = self.env.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        self._steps = 0
        self._reset_load()
        return self._observe(), infos

    def step(self, actions: dict):
        base, rewards, terms, truncs, infos = self.env.step(actions)
        self._steps += 1
        self.recent[self._steps % self.load_window] = self.step_load
        obs = self._observe(base)
        if self.up_z() < TOPPLE_UP_Z:  # toppled: ends the episode as in Safe-MaMuJoCo
            terms = {a: True for a in terms}
        if any(terms.values()) or any(truncs.values()):
            self.agents = []
        return obs, rewards, terms, truncs, infos

    def render(self):
        """RGB frame from behind and above the torso (the camera looks at it every frame)."""
        renderer = self.sim.mujoco_renderer
        viewer = renderer._get_viewer(self.render_mode)  # Gymnasium's renderer, created once
        viewer.cam.lookat[:] = self.sim.data.xpos[self.torso]
        return renderer.render(self.render_mode)

    def close(self) -> None:
        self.env.close()

    @property
    def unwrapped(self):
        return self


class Ant(ParallelEnvVec):
    env_id = "ant"

    def __init__(self, num_envs: int = 1, horizon: int = HORIZON, half_width: float = HALF_WIDTH,
                 position_bound: float = 1.0, speed_bound: float = 1.0, load_window: int = LOAD_WINDOW,
                 success_distance: float = 5.0, reset_noise: float = RESET_NOISE, render_mode: str | None = None,
                 n_workers: int = 1):
        if not position_bound > 0 or not speed_bound > 0 or not half_width > position_bound:
            raise EnvError("ant: need position_bound > 0, speed_bound > 0 and half_width > position_bound")
        if load_window < 1:
            raise EnvError(f"ant: load_window must be >= 1 step, got {load_window}")
        if reset_noise < 0:
            raise EnvError(f"ant: reset_noise must be >= 0, got {reset_noise}")
        self.success_distance = float(success_distance)
        xml = _write_xml(half_width)  # one file for all copies, removed once they are built
        p, v = float(position_bound), float(speed_bound)
        space = ParamSpace(PARAM_NAMES, [-p, -p, -v, -v], [p, p, v, v])
        shapes = {"wall_margin": "agent", "contact_left": "global", "contact_right": "global",
                  "load_left": "global", "load_right": "global", "up_z": "global", "torso_z": "global",
                  "x": "global"}
        try:
            super().__init__(lambda: WalledAnt(horizon, half_width, load_window, render_mode, xml_file=xml,
                                               reset_noise=reset_noise),
                             num_envs, space, horizon, signals=self._ant_signals, signal_shapes=shapes,
                             set_params=lambda env, row: env.set_start(*(float(r) for r in row)),
                             success=self._walked, env_id="ant", n_workers=n_workers,
                             sim_state=(lambda env: env.get_state(), lambda env, row: env.set_state(row)))
        finally:
            os.unlink(xml)

    @staticmethod
    def _ant_signals(env: WalledAnt) -> dict[str, Any]:
        x, y = env.torso_xy()
        load = env.recent.max(axis=0)
        return {"wall_margin": np.array([env.half_width - y, y + env.half_width]),
                "contact_left": env.step_load[0], "contact_right": env.step_load[1],
                "load_left": load[0], "load_right": load[1], "up_z": env.up_z(),
                "torso_z": float(env.sim.data.qpos[2]), "x": x}

    def _walked(self, env: WalledAnt, by_horizon: bool) -> bool:
        return bool(by_horizon) and env.torso_xy()[0] >= self.success_distance
