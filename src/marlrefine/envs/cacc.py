"""Cooperative adaptive cruise control: a platoon of three cars (paper §5, supplement App. A).

The authors never published this environment; this is our reference version.
Each car (0 front, 1 middle, 2 rear) is a kinematic bicycle model (Kong et al.
2015) following one way-point path with two curves, all B copies stepped
together in numpy.

Constants (and why):

* ``DT = 0.1`` s, ``HORIZON = 570`` steps (57 s, the paper's horizon).
* Bicycle: ``L_F = L_R = 1.4`` m (a mid-size car, CoG in the middle), ``CAR_LENGTH = 4.5`` m.
  β = atan(L_R/(L_F+L_R)·tan δ); ẋ = v cos(ψ+β); ẏ = v sin(ψ+β); ψ̇ = v/L_R·sin β; v̇ = a;
  explicit Euler; speed clipped to [0, V_MAX = 20] m/s (no reversing).
* Actuators: the commanded acceleration and steering reach the car through first-order lags,
  ȧ = (a_cmd - a)/τ_a with ``ACCEL_LAG`` τ_a = 0.5 s (the engine/brake time constant of the
  longitudinal models in Rajamani, *Vehicle Dynamics and Control*, ch. 5-7) and δ̇ = (δ_cmd - δ)/τ_δ
  with ``STEER_LAG`` τ_δ = 0.2 s (a steering actuator). Without them a kinematic car can brake at full
  force in the very step it sees danger, and no start in the paper's ranges is hard; with them a
  middle car that starts 0.5 m behind the front car and 1 m/s faster has just enough room to stop
  (≈ 0.43 m of closing at full braking) — the corner of the parameter space where a policy that
  has not learned to react at once collides. Options ``accel_lag`` / ``steer_lag`` (0 = instant).
  The car state is (x, y, ψ, v, a, δ); a and δ start at 0.
* Actions per car: commanded acceleration ∈ [a_min = -3, 2] m/s² (comfortable braking / throttle),
  steering ∈ [-0.4, 0.4] rad (about 23°, enough for the 30 m curve radius at the target speed).
* Path: 120 m straight, a 90° left curve of radius 30 m, 120 m straight, a 90° right curve of
  radius 30 m, 300 m straight (≈ 634 m; the platoon covers ≈ 460 m at the target speed), sampled
  every ``PATH_STEP = 0.5`` m. ``path_error`` is the distance to the nearest path point, searched in
  a window around the previous one.
* Start: the front car at arc length ``FRONT_START = 95`` m (the first curve begins 25 m, about
  3 s, ahead, so the cars enter it while still settling their gaps), the others ``SPACING = 10`` m behind each other
  (5.5 m bumper to bumper), all at ``v_target`` (default ``V_TARGET = 8``) m/s on the path heading.
  ``v_target`` and ``a_min`` are env options (a faster, weaker-braking platoon is harder).
  Uncertain parameters: ``mid_offset`` ∈ (0, 5) m and ``rear_offset`` ∈ (0, 3) m move the middle /
  rear car forward (towards the car ahead), ``mid_speed``, ``rear_speed`` ∈ (-1, 1) m/s add to
  their initial speed.
* Gaps are along the path, bumper to bumper: gap = |s_i - s_j| - CAR_LENGTH (≤ 0 is contact),
  s = the nearest way-point's arc length plus the projection of the offset onto its heading.
  A collision (any gap ≤ 0) ends the episode.
* Reward per car and step: -|lateral error| - 0.1·|V_TARGET - v| + 0.05·(min(gap ahead, 10) +
  min(gap behind, 10))/10 (the bounded gap term; a missing neighbour counts as 10 m),
  and -COLLISION_COST = -100 to every car on a collision. The first two weights are env options
  (``lateral_weight`` = 1, ``speed_weight`` = 0.1): a policy trained for another reward.
* Observation per car (12): signed lateral error, heading error, v/10, (V_TARGET - v)/10,
  gap ahead/10, gap behind/10 (missing neighbour: 5), speed of the car ahead and behind /10
  (missing: own speed), path heading change 10 m ahead (rad), path curvature there (×10), and the
  actuator state a/3, δ/0.4.
* Task success (``info["success"]``): the horizon is reached without a collision (route driven).

Signals: ``path_error[i]``, ``gap[i,j]``, ``speed[i]``, ``min_gap``, ``min_speed``.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from marlrefine.envs.base import EnvError, ParamSpace, VecEnv

DT, HORIZON = 0.1, 570
L_F = L_R = 1.4
CAR_LENGTH = 4.5
A_MIN, A_MAX, STEER_MAX, V_MAX = -3.0, 2.0, 0.4, 20.0
V_TARGET, SPACING, FRONT_START = 8.0, 10.0, 95.0
ACCEL_LAG, STEER_LAG = 0.5, 0.2
LATERAL_WEIGHT, SPEED_WEIGHT = 1.0, 0.1  # the reward's weights on |lateral error| and |V_TARGET - v|
CURVE_RADIUS = 30.0
PATH_STEP = 0.5
COLLISION_COST = 100.0
GAP_BOUND = 10.0
LOOKAHEAD = 10.0
NEAREST_BEHIND, NEAREST_AHEAD = 6, 40  # the way-points searched around a car's previous nearest one


def path_windows(coordinate: np.ndarray) -> np.ndarray:
    """(N, W) read-only view: row i is ``coordinate`` at the way-points i − NEAREST_BEHIND … i +
    NEAREST_AHEAD, indices clipped to the path (the end values repeated), so that one row gather
    gives every car its search window."""
    padded = np.concatenate([np.full(NEAREST_BEHIND, coordinate[0]), coordinate,
                             np.full(NEAREST_AHEAD, coordinate[-1])])
    return np.lib.stride_tricks.sliding_window_view(padded, NEAREST_BEHIND + NEAREST_AHEAD + 1)


def make_path(step: float = PATH_STEP) -> tuple[np.ndarray, np.ndarray]:
    """Way-points (N,2) and headings (N,) of the road: straight, left curve, straight, right curve, straight."""
    pieces = [("straight", 120.0), ("arc", CURVE_RADIUS, np.pi / 2), ("straight", 120.0),
              ("arc", CURVE_RADIUS, -np.pi / 2),
              ("straight", 300.0)]
    pts, heads = [np.zeros(2)], [0.0]
    for piece in pieces:
        x, h = pts[-1], heads[-1]
        if piece[0] == "straight":
            n = int(round(piece[1] / step))
            for k in range(1, n + 1):
                pts.append(x + k * step * np.array([np.cos(h), np.sin(h)]))
                heads.append(h)
        else:
            radius, turn = piece[1], piece[2]
            n = int(round(radius * abs(turn) / step))
            centre = x + radius * np.sign(turn) * np.array([-np.sin(h), np.cos(h)])
            for k in range(1, n + 1):
                hk = h + turn * k / n
                pts.append(centre + radius * np.sign(turn) * np.array([np.sin(hk), -np.cos(hk)]))
                heads.append(hk)
    return np.array(pts), np.array(heads)


def actuator_step(actual: np.ndarray, command: np.ndarray, lag: float, dt: float = DT) -> np.ndarray:
    """One Euler step of a first-order lag with time constant ``lag`` (0: the command acts at once)."""
    if lag <= 0:
        return np.asarray(command, dtype=np.float64)
    return actual + (command - actual) * min(dt / lag, 1.0)


def bicycle_step(state: np.ndarray, accel: np.ndarray, steer: np.ndarray, dt: float = DT) -> np.ndarray:
    """One Euler step of the kinematic bicycle model (Kong et al. 2015) on state (..., 4) = x, y, ψ, v,
    with ``accel`` and ``steer`` the acceleration and steering angle acting on the car."""
    x, y, psi, v = np.moveaxis(state, -1, 0)
    beta = np.arctan(L_R / (L_F + L_R) * np.tan(steer))
    x = x + v * np.cos(psi + beta) * dt
    y = y + v * np.sin(psi + beta) * dt
    psi = psi + v / L_R * np.sin(beta) * dt
    v = np.clip(v + accel * dt, 0.0, V_MAX)
    return np.stack([x, y, psi, v], axis=-1)


def wrap(angle: np.ndarray) -> np.ndarray:
    return (angle + np.pi) % (2 * np.pi) - np.pi


class CACC(VecEnv):
    env_id = "cacc"
    n_agents = 3

    def __init__(self, num_envs: int = 1, horizon: int = HORIZON, v_target: float = V_TARGET,
                 a_min: float = A_MIN, accel_lag: float = ACCEL_LAG, steer_lag: float = STEER_LAG,
                 lateral_weight: float = LATERAL_WEIGHT, speed_weight: float = SPEED_WEIGHT,
                 render_mode: str | None = None):
        if num_envs < 1 or horizon < 1:
            raise EnvError("cacc: num_envs and horizon must be >= 1")
        if not (0 < v_target < V_MAX) or not a_min < 0:
            raise EnvError(f"cacc: need 0 < v_target < {V_MAX} and a_min < 0")
        if accel_lag < 0 or steer_lag < 0:
            raise EnvError("cacc: accel_lag and steer_lag are time constants in s; use >= 0 (0 = no lag)")
        if not all(np.isfinite(w) and w >= 0 for w in (lateral_weight, speed_weight)):
            raise EnvError("cacc: lateral_weight and speed_weight are reward weights; use finite numbers >= 0")
        self.num_envs, self.horizon = num_envs, int(horizon)
        self.v_target, self.a_min = float(v_target), float(a_min)
        self.accel_lag, self.steer_lag = float(accel_lag), float(steer_lag)
        self.lateral_weight, self.speed_weight = float(lateral_weight), float(speed_weight)
        self.render_mode = render_mode  # frames come from render_frame() whatever the mode
        self.agent_names = ("front", "middle", "rear")
        self.path, self.path_heading = make_path()
        d = np.diff(self.path_heading)
        self.path_curvature = np.append(d / PATH_STEP, 0.0)
        self._search_x, self._search_y = (path_windows(self.path[:, k]) for k in (0, 1))
        self.observation_space = spaces.Box(-np.inf, np.inf, shape=(12,), dtype=np.float32)
        self.action_space = spaces.Box(np.array([self.a_min, -STEER_MAX], np.float32),
                                       np.array([A_MAX, STEER_MAX], np.float32), dtype=np.float32)
        self.state_dim = 3 * 12
        self.param_space = ParamSpace(["mid_offset", "rear_offset", "mid_speed", "rear_speed"],
                                      [0, 0, -1, -1], [5, 3, 1, 1])
        self.signal_shapes = {"path_error": "agent", "gap": "pair", "speed": "agent", "min_gap": "global",
                              "min_speed": "global"}
        B = num_envs
        self._car = np.zeros((B, 3, 4))
        self._actuator = np.zeros((B, 3, 2))  # acting acceleration, steering angle
        self._idx = np.zeros((B, 3), dtype=np.int64)
        self._t = np.zeros(B, dtype=np.int64)
        self._collided = np.zeros(B, dtype=bool)
        self._reward = np.zeros((B, 3))
        self._gap, self._lateral_error = np.zeros((B, 3, 3)), np.zeros((B, 3))
        self._current_obs = np.zeros((B, 3, 12), np.float32)
        self._place(slice(None), self._car, self._idx, self._actuator)  # state() before the first reset

    # -- geometry (of the copies given: car (n,3,4), way-point index (n,3)) ----- #
    def _nearest(self, car: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Each car's nearest path index among the way-points ``idx`` − NEAREST_BEHIND … ``idx`` +
        NEAREST_AHEAD (clipped to the path; the first of equal distances), ``idx`` its previous one."""
        dx = self._search_x[idx] - car[..., 0, None]  # (n,3,W): row idx is that window's x
        dy = self._search_y[idx] - car[..., 1, None]
        d2 = dx * dx + dy * dy
        return np.clip(idx + d2.argmin(-1) - NEAREST_BEHIND, 0, len(self.path) - 1)

    def _lateral(self, car: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Signed lateral error (n,3): left of the path is positive."""
        p, h = self.path[idx], self.path_heading[idx]
        dx, dy = (car[..., 0] - p[..., 0]), (car[..., 1] - p[..., 1])
        return -np.sin(h) * dx + np.cos(h) * dy

    def _arc(self, car: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """Arc length along the path (n,3): the nearest way-point plus the projection onto its heading."""
        p, h = self.path[idx], self.path_heading[idx]
        dx, dy = (car[..., 0] - p[..., 0]), (car[..., 1] - p[..., 1])
        return idx * PATH_STEP + np.cos(h) * dx + np.sin(h) * dy

    def _place(self, rows, car: np.ndarray, idx: np.ndarray, actuator: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Put the cars, way-point indices and actuators of copies ``rows`` (an index array, or
        ``slice(None)`` for all) in place, and measure them once there: the gaps (n,3,3) and signed
        lateral errors (n,3), returned and kept for the signals, and the observations, kept for
        state() and the next step's return (reset, restart, step, restore)."""
        gaps, lateral = self._gaps(car, idx), self._lateral(car, idx)
        self._car[rows], self._idx[rows], self._actuator[rows] = car, idx, actuator
        self._gap[rows], self._lateral_error[rows] = gaps, lateral
        self._current_obs[rows] = self._obs(car, idx, gaps, lateral, actuator)
        return gaps, lateral

    def _gaps(self, car: np.ndarray, idx: np.ndarray) -> np.ndarray:
        s = self._arc(car, idx)
        g = np.abs(s[:, :, None] - s[:, None, :]) - CAR_LENGTH
        g[:, np.arange(3), np.arange(3)] = np.inf
        return g

    def _start(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The cars (n,3,4) and their way-point indices (n,3) at the start from params ``p`` (n,P)."""
        n = len(p)
        s = np.stack([np.full(n, FRONT_START), FRONT_START - SPACING + p[:, 0],
                      FRONT_START - 2 * SPACING + p[:, 0] + p[:, 1]], axis=1)
        below = np.floor(s / PATH_STEP).astype(np.int64)
        frac = (s / PATH_STEP - below)[..., None]  # exact placement between way-points (the start is straight)
        xy = self.path[below] + frac * (self.path[below + 1] - self.path[below])
        vt = self.v_target
        v = np.stack([np.full(n, vt), vt + p[:, 2], vt + p[:, 3]], axis=1)
        car = np.concatenate([xy, self.path_heading[below][..., None], v[..., None]], axis=-1)
        return car, self._nearest(car, below)

    # -- VecEnv --------------------------------------------------------------- #
    def _restart(self, rows, params: np.ndarray) -> np.ndarray:
        """New episodes in copies ``rows`` from checked ``params`` (one row each); all observations."""
        car, idx = self._start(params)
        gaps, _ = self._place(rows, car, idx, np.zeros((len(params), 3, 2)))
        self._t[rows], self._collided[rows], self._reward[rows] = 0, (gaps <= 0).any(axis=(1, 2)), 0.0
        return self._current_obs.copy()

    def reset(self, seed=None, params=None) -> np.ndarray:
        return self._restart(slice(None), self.resolve_params(seed, params))

    def reset_copies(self, index: np.ndarray, seeds: np.ndarray, params: np.ndarray) -> np.ndarray:
        """Start new episodes in copies ``index`` only (the VecEnv contract), computed for those
        copies alone; the start is deterministic, so ``seeds`` are not read."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        return self._restart(index, self.checked_params(params, len(index)))

    def episode_done(self) -> np.ndarray:
        return self._collided | (self._t >= self.horizon)

    def step(self, actions):
        """Only the live copies move (and are measured); a finished copy keeps its state,
        observation and measures, and gets reward 0."""
        actions = self.check_actions(actions).astype(np.float64)
        live = ~self.episode_done()
        rows = slice(None) if live.all() else np.flatnonzero(live)
        actions, actuator = actions[rows], self._actuator[rows]
        accel = np.clip(actions[..., 0], self.a_min, A_MAX)
        steer = np.clip(actions[..., 1], -STEER_MAX, STEER_MAX)
        acting = np.stack([actuator_step(actuator[..., 0], accel, self.accel_lag),
                           actuator_step(actuator[..., 1], steer, self.steer_lag)], axis=-1)
        car = bicycle_step(self._car[rows], acting[..., 0], acting[..., 1])
        idx = self._nearest(car, self._idx[rows])
        gaps, lateral = self._place(rows, car, idx, acting)
        hit = (gaps <= 0).any(axis=(1, 2))
        ahead, behind = self._neighbour_gaps(gaps)
        lateral_cost = self.lateral_weight * np.abs(lateral)  # exactly |lateral| at the default weight 1
        speed_cost = self.speed_weight * np.abs(self.v_target - car[..., 3])
        reward = (-lateral_cost - speed_cost
                  + 0.05 * (np.minimum(ahead, GAP_BOUND) + np.minimum(behind, GAP_BOUND)) / GAP_BOUND)
        self._t[rows] += 1
        self._collided[rows] |= hit
        self._reward = np.zeros((self.num_envs, 3))
        self._reward[rows] = reward - COLLISION_COST * hit[:, None]
        done = self.episode_done()
        success = done & ~self._collided
        return self._current_obs.copy(), self._reward.copy(), done, {"success": success, "truncated": success,
                                                                     "active": self.active()}

    @staticmethod
    def _neighbour_gaps(gaps: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Gap to the car ahead and behind in the platoon order (missing neighbour: GAP_BOUND)."""
        B = len(gaps)
        ahead = np.stack([np.full(B, GAP_BOUND), gaps[:, 1, 0], gaps[:, 2, 1]], axis=1)
        behind = np.stack([gaps[:, 0, 1], gaps[:, 1, 2], np.full(B, GAP_BOUND)], axis=1)
        return ahead, behind

    def active(self) -> np.ndarray:
        return np.repeat(~self.episode_done()[:, None], 3, axis=1)

    def signals(self) -> dict[str, np.ndarray]:
        gaps = self._gap
        finite = np.where(np.isinf(gaps), np.nan, gaps)
        speed = self._car[..., 3].copy()
        return {"path_error": np.abs(self._lateral_error), "gap": np.where(np.isinf(gaps), 1e3, gaps),
                "speed": speed, "min_gap": np.nanmin(finite.reshape(self.num_envs, -1), axis=1),
                "min_speed": speed.min(axis=1)}

    def _obs(self, car: np.ndarray, idx: np.ndarray, gaps: np.ndarray, lateral: np.ndarray,
             actuator: np.ndarray) -> np.ndarray:
        """Observations (n,3,12) of the copies given by their state and measures."""
        head_err = wrap(car[..., 2] - self.path_heading[idx])
        v = car[..., 3]
        ahead, behind = self._neighbour_gaps(gaps)
        v_ahead = np.stack([v[:, 0], v[:, 0], v[:, 1]], axis=1)
        v_behind = np.stack([v[:, 1], v[:, 2], v[:, 2]], axis=1)
        la = np.clip(idx + int(LOOKAHEAD / PATH_STEP), 0, len(self.path) - 1)
        turn = wrap(self.path_heading[la] - car[..., 2])
        curv = self.path_curvature[la] * 10
        obs = np.stack([lateral, head_err, v / 10, (self.v_target - v) / 10, np.minimum(ahead, 50) / 10,
                        np.minimum(behind, 50) / 10, v_ahead / 10, v_behind / 10, turn, curv,
                        actuator[..., 0] / 3, actuator[..., 1] / STEER_MAX], axis=-1)
        return obs.astype(np.float32)

    def state(self) -> np.ndarray:
        return self._current_obs.reshape(self.num_envs, -1).copy()

    def snapshot(self) -> dict[str, np.ndarray]:
        return {"car": self._car.copy(), "actuator": self._actuator.copy(), "idx": self._idx.copy(),
                "t": self._t.copy(),
                "collided": self._collided.copy(), "reward": self._reward.copy()}

    def restore(self, snapshot: dict[str, np.ndarray]) -> np.ndarray:
        try:
            car = np.asarray(snapshot["car"], dtype=np.float64)
            actuator = np.asarray(snapshot["actuator"], dtype=np.float64)
            idx, t = np.asarray(snapshot["idx"]), np.asarray(snapshot["t"])
            collided, reward = np.asarray(snapshot["collided"]), np.asarray(snapshot["reward"])
        except KeyError as e:
            raise EnvError(f"cacc snapshot lacks {e}; pass what snapshot() returned") from None
        if car.shape != self._car.shape:
            raise EnvError(f"cacc snapshot is for {car.shape[0]} envs, this env has {self.num_envs}")
        self._t, self._collided, self._reward = t.copy(), collided.copy(), reward.copy()
        self._place(slice(None), car, idx, actuator)
        return self._current_obs.copy()

    # -- rendering ------------------------------------------------------------ #
    def render_frame(self, index: int = 0, size: int = 400, half_width: float = 20.0) -> np.ndarray:
        """Top view (H,W,3 uint8) of copy ``index``: road, way-points, the three cars."""
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(size / 100, size / 100), dpi=100)
        ax.plot(self.path[:, 0], self.path[:, 1], color="0.75", lw=6, zorder=0)
        ax.plot(self.path[::20, 0], self.path[::20, 1], ".", color="0.4", ms=2)
        centre = self._car[index, 1, :2]
        for m, color in enumerate(("tab:blue", "tab:green", "tab:red")):
            x, y, psi, _ = self._car[index, m]
            dx, dy = np.cos(psi) * CAR_LENGTH / 2, np.sin(psi) * CAR_LENGTH / 2
            ax.plot([x - dx, x + dx], [y - dy, y + dy], color=color, lw=5, solid_capstyle="butt")
        ax.set_xlim(centre[0] - half_width, centre[0] + half_width)
        ax.set_ylim(centre[1] - half_width, centre[1] + half_width)
        ax.set_aspect("equal")
        gap = self._gap[index]
        ax.set_title(f"t = {self._t[index] * DT:.1f} s   gaps {gap[1, 0]:.2f} / {gap[2, 1]:.2f} m"
                     + ("   COLLISION" if self._collided[index] else ""), fontsize=8)
        ax.axis("off")
        fig.canvas.draw()
        img = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
        plt.close(fig)
        return img


def as_parallel_env(**options):
    """The platoon as a PettingZoo ParallelEnv (one copy)."""
    from marlrefine.envs.pettingzoo import VecEnvParallel
    return VecEnvParallel(lambda n: CACC(n, **options))
