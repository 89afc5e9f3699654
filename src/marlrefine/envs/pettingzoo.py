"""Adapters between marlrefine's :class:`VecEnv` and PettingZoo's ``ParallelEnv``.

:class:`VecEnvParallel` exposes one copy of any VecEnv (B = 1) through the
PettingZoo Parallel API, so that standard tooling (``parallel_api_test``,
wrappers, other trainers) can drive marlrefine's native envs.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from pettingzoo import ParallelEnv

from marlrefine.envs.base import SIGNAL_KINDS, EnvError, VecEnv


class VecEnvParallel(ParallelEnv):
    """One copy of a VecEnv as a PettingZoo ParallelEnv.

    ``options={"params": [...]}`` in ``reset`` fixes the uncertain initial
    parameters. Agents that finish leave ``agents``; ``infos[agent]`` carries
    ``success`` at the end of the episode.
    """

    def __init__(self, make_vec_env: Callable[[int], VecEnv], render_mode: str | None = None):
        self.env = make_vec_env(1)
        self.possible_agents = list(self.env.agent_names)
        self.agents: list[str] = []
        self.render_mode = render_mode
        self.metadata = {"name": f"marlrefine/{self.env.env_id}", "render_modes": [], "is_parallelizable": True}

    def observation_space(self, agent: str):
        return self.env.observation_space

    def action_space(self, agent: str):
        return self.env.action_space

    def state(self) -> np.ndarray:
        return self.env.state()[0]

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None):
        params = None if not options or "params" not in options else np.asarray(options["params"], float)[None]
        obs = self.env.reset(seed=seed, params=params)
        self.agents = list(self.possible_agents)
        return ({a: obs[0, m] for m, a in enumerate(self.possible_agents)},
                {a: {} for a in self.possible_agents})

    def step(self, actions: dict[str, Any]):
        idx = {a: m for m, a in enumerate(self.possible_agents)}
        was_active = self.env.active()[0]
        joint = np.zeros(  # finished agents' actions are ignored by the env
           (1, self.env.n_agents) + tuple(self.env.action_space.shape or ()),
                         dtype=self.env.action_space.dtype)
        for a, act in actions.items():
            joint[0, idx[a]] = act
        obs, reward, done, info = self.env.step(joint)
        now_active = info["active"][0]
        live = [a for a in self.agents]
        terminations = {a: bool((was_active[idx[a]] and not now_active[idx[a]]) and not info["truncated"][0])
                        for a in live}
        truncations = {a: bool(info["truncated"][0]) for a in live}
        infos = {a: ({"success": bool(info["success"][0])} if done[0] else {}) for a in live}
        out = ({a: obs[0, idx[a]] for a in live}, {a: float(reward[0, idx[a]]) for a in live},
               terminations, truncations, infos)
        self.agents = [a for a in live if not (terminations[a] or truncations[a])]
        return out


@dataclass(frozen=True)
class _Callbacks:
    """The env-specific functions of a :class:`ParallelEnvVec` (see its docstring)."""

    signals: Callable[[ParallelEnv], dict[str, Any]]
    signal_names: tuple[str, ...]
    set_params: Callable | None
    success: Callable[[ParallelEnv, bool], bool]
    state: Callable[[ParallelEnv], np.ndarray] | None
    sim_state: tuple[Callable, Callable] | None


class _Copies:
    """The simulator side of :class:`ParallelEnvVec`: ``len(envs)`` PettingZoo envs and the
    buffers they write (in the parent process, or in a worker over shared memory)."""

    def __init__(self, envs: list, buffers: dict[str, np.ndarray], agent_names: tuple[str, ...], horizon: int,
                 act_dtype, callbacks: _Callbacks):
        self.envs, self.buf, self.agent_names, self.horizon, self.act_dtype = envs, buffers, agent_names, horizon, act_dtype
        self.signals_fn, self.signal_names = callbacks.signals, list(callbacks.signal_names)
        self.set_params, self.success_fn, self.state_fn = callbacks.set_params, callbacks.success, callbacks.state
        self.get_sim: Callable | None = None
        self.set_sim: Callable | None = None
        if callbacks.sim_state is not None:
            self.get_sim, self.set_sim = callbacks.sim_state

    def _write_obs(self, b: int, obs: dict) -> None:
        self.buf["obs"][b] = 0.0
        for m, a in enumerate(self.agent_names):
            if a in obs:
                self.buf["obs"][b, m] = np.asarray(obs[a], np.float32).reshape(-1)

    def _write_signals(self, b: int) -> None:
        raw = self.signals_fn(self.envs[b])
        missing = set(self.signal_names) - set(raw)
        if missing:
            raise EnvError(f"the signal function did not return {sorted(missing)}")
        for k in self.signal_names:
            value, want = np.asarray(raw[k], np.float64), self.buf["sig_" + k].shape[1:]
            if value.shape != want:  # never broadcast: a scalar declared 'agent' would hide a bug
                raise EnvError(f"signal '{k}' has shape {value.shape} but its signal_shapes kind needs {want} "
                               f"(global: a scalar, agent: (M,), pair: (M, M)); fix the signal or its kind")
            self.buf["sig_" + k][b] = value

    def _active(self, b: int) -> None:
        self.buf["active"][b] = [a in self.envs[b].agents for a in self.agent_names]

    def reset_one(self, b: int) -> None:
        env = self.envs[b]
        obs, _ = env.reset(seed=int(self.buf["seeds"][b]))
        if self.set_params is not None:
            fresh = self.set_params(env, self.buf["params"][b].copy())
            obs = obs if fresh is None else fresh
        self._write_obs(b, obs)
        self._active(b)
        self.buf["t"][b], self.buf["done"][b], self.buf["success"][b] = 0, not env.agents, False
        self.buf["reward"][b] = 0.0
        self._write_signals(b)
        self._save_sim(b)

    def _save_sim(self, b: int) -> None:
        if self.get_sim is not None:
            self.buf["sim"][b] = self.get_sim(self.envs[b])

    def step_one(self, b: int, joint: np.ndarray) -> None:
        env = self.envs[b]
        acts = {a: joint[m].astype(self.act_dtype) for m, a in enumerate(self.agent_names) if a in env.agents}
        obs, rew, term, trunc, _ = env.step(acts)
        self.buf["t"][b] += 1
        self.buf["reward"][b] = [float(rew.get(a, 0.0)) for a in self.agent_names]
        self._write_obs(b, obs)
        self._active(b)
        t = int(self.buf["t"][b])
        by_horizon = t >= self.horizon or (bool(trunc) and all(trunc.values()) and not any(term.values()))
        if not env.agents or t >= self.horizon:
            self.buf["done"][b], self.buf["active"][b] = True, False
            self.buf["success"][b] = bool(self.success_fn(env, bool(by_horizon)))
        self._write_signals(b)
        self._save_sim(b)

    # commands, over all copies of this shard; each leaves the critic state computed too, so a
    # step costs one round trip to the workers
    def reset(self) -> None:
        for b in range(len(self.envs)):
            self.reset_one(int(b))
        self.state()

    def reset_marked(self) -> None:
        """Reset only the copies whose "refill" flag is set (a refill of finished copies)."""
        for b in np.flatnonzero(self.buf["refill"]):
            self.reset_one(int(b))
        self.state()

    def step(self) -> None:
        for b in np.flatnonzero(~self.buf["done"]):
            self.step_one(int(b), self.buf["actions"][b])
        self.state()

    def restore(self) -> None:
        for b in range(len(self.envs)):
            self.reset_one(int(b))
            for k in range(int(self.buf["restore_t"][b])):
                if self.buf["done"][b]:
                    break
                self.step_one(b, self.buf["log"][b, k])
        self.state()

    def load_sim(self) -> None:
        """Set every copy to its row of the "sim" buffer (exact state restore, no replay)."""
        assert self.set_sim is not None, "load_sim needs sim_state callbacks"
        for b in range(len(self.envs)):
            obs = self.set_sim(self.envs[b], self.buf["sim"][b].copy())
            self._write_obs(b, obs)
            self._active(b)
            if self.buf["done"][b]:
                self.buf["active"][b] = False
            self.buf["reward"][b] = 0.0
            self._write_signals(b)
        self.state()

    def state(self) -> None:
        if self.state_fn is None:  # the concatenated observations: read from "obs" directly
            return
        for b, env in enumerate(self.envs):
            self.buf["state"][b] = np.asarray(self.state_fn(env), np.float32).reshape(-1)

    def close(self) -> None:
        for env in self.envs:
            env.close()


def _shared(shape: tuple, dtype) -> np.ndarray:
    """A zeroed array in shared memory (inherited by forked workers)."""
    import multiprocessing as mp

    dtype = np.dtype(dtype)
    raw = mp.RawArray("b", max(1, int(np.prod(shape)) * dtype.itemsize))
    return np.frombuffer(raw, dtype=dtype, count=int(np.prod(shape))).reshape(shape)


def _worker(conn, copies_factory) -> None:
    """Run shard commands sent as bytes; reply b"ok" or the error text (no pickling)."""
    try:
        copies = copies_factory()
        conn.send_bytes(b"ok")
    except Exception as e:  # noqa: BLE001 - reported to the parent in one line
        conn.send_bytes(f"{type(e).__name__}: {e}".encode())
        return
    while True:
        cmd = conn.recv_bytes().decode()
        if cmd == "close":
            copies.close()
            conn.send_bytes(b"ok")
            return
        try:
            getattr(copies, cmd)()
            conn.send_bytes(b"ok")
        except Exception as e:  # noqa: BLE001
            conn.send_bytes(f"{type(e).__name__}: {e}".encode())


class ParallelEnvVec(VecEnv):
    """B copies of any PettingZoo ``ParallelEnv`` as a :class:`VecEnv` (stepped in a loop).

    ``make_env()`` builds one copy. ``set_params(env, params_row)`` is called right after
    ``env.reset(seed=...)`` to impose the uncertain initial conditions (edit the simulator) and
    returns the fresh first observations ``{agent: obs}`` (or None to keep reset's).
    ``signals(env)`` returns the spec signals of one copy: scalars (global), (M,) (agent) or
    (M,M) (pair) arrays, as ``signal_shapes`` declares. ``success(env, ended_by_horizon)`` says
    whether a finished episode completed the task (default: it reached the horizon).
    ``state(env)`` gives the centralised critic's input (default: every agent's observation,
    concatenated; pass ``lambda env: env.state()`` to use the env's own global state).

    Agents that leave ``env.agents`` are masked (zero obs and reward, ``active`` False); a copy
    is done when no agent is left or after ``horizon`` steps. Signals of a finished copy stay
    frozen at its last state. ``snapshot()`` records (seed, params, actions so far) and
    ``restore()`` rebuilds the state by exact replay, so stepping must be deterministic given
    the seed (PettingZoo's SISL and MaMuJoCo envs are).

    ``sim_state = (get, set)`` replaces the replay by an exact state copy where the simulator has
    one (MuJoCo's ``mj_getState``/``mj_setState``): ``get(env)`` returns the whole state of one
    copy as a 1-D float array (taken after every reset and step), ``set(env, row)`` restores it
    and returns the observations ``{agent: obs}``. Snapshots then carry it and restore costs no
    steps.

    ``n_workers > 1`` shards the copies: the first shard is stepped in this process, the others
    in forked worker processes that share the arrays with it (no pickling). Every copy is its
    own simulator, so the results do not depend on ``n_workers``.
    """

    def __init__(self, make_env: Callable[[], ParallelEnv], num_envs: int, param_space, horizon: int, *,
                 signals: Callable[[ParallelEnv], dict[str, Any]], signal_shapes: dict[str, str],
                 set_params: Callable[[ParallelEnv, np.ndarray], dict | None] | None = None,
                 success: Callable[[ParallelEnv, bool], bool] | None = None,
                 state: Callable[[ParallelEnv], np.ndarray] | None = None, env_id: str = "pettingzoo",
                 n_workers: int = 1,
                 sim_state: tuple[Callable[[ParallelEnv], np.ndarray], Callable[[ParallelEnv, np.ndarray], dict]]
                 | None = None):
        if num_envs < 1 or horizon < 1 or n_workers < 1:
            raise EnvError(f"{env_id}: num_envs, horizon and n_workers must be >= 1")
        self.env_id, self.num_envs, self.horizon = env_id, int(num_envs), int(horizon)
        for name, kind in dict(signal_shapes).items():
            if kind not in SIGNAL_KINDS:
                raise EnvError(f"{env_id}: signal_shapes['{name}'] is {kind!r}; use one of "
                               f"{', '.join(map(repr, SIGNAL_KINDS))}")
        self.param_space, self.signal_shapes = param_space, dict(signal_shapes)
        probe = make_env()
        self.agent_names = tuple(probe.possible_agents)
        self.n_agents = M = len(self.agent_names)
        self.observation_space = probe.observation_space(self.agent_names[0])
        self.action_space = probe.action_space(self.agent_names[0])
        for a in self.agent_names[1:]:
            if probe.observation_space(a).shape != self.observation_space.shape or \
                    probe.action_space(a).shape != self.action_space.shape:
                raise EnvError(f"{env_id}: agents need equal observation and action spaces for a shared policy; "
                               f"'{a}' differs from '{self.agent_names[0]}'")
        act_shape = tuple(self.action_space.shape or ())
        act_dtype = self.action_space.dtype if act_shape else np.int64
        obs_dim = int(np.prod(self.observation_space.shape or ()))
        probe.reset(seed=0)
        state_dim = M * obs_dim if state is None else int(np.asarray(state(probe)).size)
        self.state_dim = state_dim
        self.sim_state = sim_state
        sim_dim = 0 if sim_state is None else int(np.asarray(sim_state[0](probe)).size)
        B, P = self.num_envs, param_space.dim
        pair = {"global": (), "agent": (M,), "pair": (M, M)}
        self.n_workers = min(int(n_workers), B)
        alloc = _shared if self.n_workers > 1 else (lambda shape, dtype: np.zeros(shape, dtype))
        spec = {"obs": ((B, M, obs_dim), np.float32), "reward": ((B, M), np.float64), "active": ((B, M), bool),
                "done": ((B,), bool), "success": ((B,), bool), "t": ((B,), np.int64), "seeds": ((B,), np.int64),
                "params": ((B, P), np.float64), "actions": ((B, M) + act_shape, act_dtype),
                "restore_t": ((B,), np.int64), "refill": ((B,), bool), "log": ((B, self.horizon, M) + act_shape, act_dtype),
                "state": ((B, state_dim if state is not None else 0), np.float32), "sim": ((B, sim_dim), np.float64)}
        spec.update({"sig_" + k: ((B,) + pair[v], np.float64) for k, v in self.signal_shapes.items()})
        self._buf = {k: alloc(shape, dtype) for k, (shape, dtype) in spec.items()}
        self._buf["done"][:] = True
        self._log = np.zeros_like(self._buf["log"])  # the current episode's actions (snapshots share it)
        callbacks = _Callbacks(signals, tuple(self.signal_shapes), set_params,
                               success or (lambda env, by_horizon: by_horizon), state, sim_state)
        self._shards = np.array_split(np.arange(B), self.n_workers)

        def copies(idx, envs=None):
            view = {k: v[idx[0]: idx[-1] + 1] for k, v in self._buf.items()}
            envs = envs if envs is not None else [make_env() for _ in idx]
            return _Copies(envs, view, self.agent_names, self.horizon, act_dtype, callbacks)

        # shard 0 is stepped here, shards 1.. in forked workers (n_workers processes in all)
        self._conns, self._procs = [], []
        if self.n_workers > 1:
            import multiprocessing as mp

            ctx = mp.get_context("fork")
            for idx in self._shards[1:]:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, lambda idx=idx: copies(idx)), daemon=True)
                proc.start()
                self._conns.append(parent)
                self._procs.append(proc)
        first = self._shards[0]
        self._local = copies(first, [probe] + [make_env() for _ in range(len(first) - 1)])
        self._gather()

    @property
    def envs(self) -> list:
        """The PettingZoo envs of the copies (n_workers = 1 only: otherwise most live in the workers)."""
        if self._conns:
            raise EnvError(f"{self.env_id}: the envs live in {self.n_workers} processes; use n_workers=1")
        return self._local.envs

    # -- shards ------------------------------------------------------------- #
    def _gather(self) -> None:
        errors = [msg for msg in (c.recv_bytes().decode() for c in self._conns) if msg != "ok"]
        if errors:
            raise EnvError(f"{self.env_id} worker: {errors[0]}")

    def _run(self, cmd: str) -> None:
        for c in self._conns:
            c.send_bytes(cmd.encode())
        try:
            getattr(self._local, cmd)()
        finally:
            self._gather()

    def close(self) -> None:
        self._local.close()
        for c in self._conns:
            c.send_bytes(b"close")
            c.recv_bytes()
        for p in getattr(self, "_procs", []):
            p.join(timeout=5)
        self._conns = []

    def __del__(self):
        try:
            if self._conns:
                self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    # -- VecEnv --------------------------------------------------------------- #
    def reset(self, seed=None, params=None) -> np.ndarray:
        p = self.resolve_params(seed, params)
        if seed is None:
            seeds = np.zeros(self.num_envs, np.int64)
        else:
            seeds = np.broadcast_to(np.asarray(seed, np.int64), (self.num_envs,)).copy()
            if np.isscalar(seed):
                seeds = seeds + np.arange(self.num_envs)
        self._buf["seeds"][:], self._buf["params"][:] = seeds, p
        self._log = np.zeros_like(self._log)  # a fresh log: earlier snapshots keep theirs
        self._run("reset")
        return self._buf["obs"].copy()

    def reset_copies(self, index, seeds, params) -> np.ndarray:
        """New episodes in copies ``index`` only (one env reset each; the others keep stepping)."""
        index = np.asarray(index, dtype=np.int64).reshape(-1)
        p = self.checked_params(params, len(index))
        b = self._buf
        b["seeds"][index], b["params"][index] = np.asarray(seeds, np.int64), p
        b["refill"][:] = False
        b["refill"][index] = True
        self._log = self._log.copy()  # earlier snapshots keep their actions
        self._log[index] = 0
        self._run("reset_marked")
        return b["obs"].copy()

    def step(self, actions):
        actions = self.check_actions(actions)
        b = self._buf
        live = ~b["done"]
        b["actions"][:] = actions
        self._log[live, b["t"][live]] = actions[live]
        self._run("step")
        reward = np.where(live[:, None], b["reward"], 0.0)
        done = b["done"].copy()
        truncated = done & (b["t"] >= self.horizon)
        return b["obs"].copy(), reward, done, {"success": b["success"] & done, "truncated": truncated,
                                               "active": b["active"].copy()}

    def episode_done(self) -> np.ndarray:
        return self._buf["done"].copy()

    def active(self) -> np.ndarray:
        return self._buf["active"].copy()

    def signals(self) -> dict[str, np.ndarray]:
        return {k: self._buf["sig_" + k].copy() for k in self.signal_shapes}

    def state(self) -> np.ndarray:
        if not self._buf["state"].shape[1]:  # default: every agent's observation, concatenated
            return self._buf["obs"].reshape(self.num_envs, -1).copy()
        return self._buf["state"].copy()  # computed by the shards after every reset/step/restore

    def snapshot(self) -> dict[str, np.ndarray]:
        # the action log is shared, not copied: a step writes only past every snapshot's t,
        # and reset/restore start a new log
        b = self._buf
        snap = {"seed": b["seeds"].copy(), "params": b["params"].copy(), "t": b["t"].copy(), "actions": self._log}
        if self.sim_state is not None:
            snap.update(sim=b["sim"].copy(), done=b["done"].copy(), success=b["success"].copy())
        return snap

    def restore(self, snapshot: dict[str, np.ndarray]) -> np.ndarray:
        try:
            seeds, params = np.asarray(snapshot["seed"]), np.asarray(snapshot["params"], np.float64)
            t, actions = np.asarray(snapshot["t"]), np.asarray(snapshot["actions"])
        except KeyError as e:
            raise EnvError(f"{self.env_id} snapshot lacks {e}; pass what snapshot() returned") from None
        if seeds.shape != (self.num_envs,):
            raise EnvError(f"{self.env_id} snapshot is for {seeds.shape[0]} envs, this env has {self.num_envs}")
        b = self._buf
        b["seeds"][:], b["params"][:], b["restore_t"][:] = seeds, params, t
        self._log = actions.copy()
        if self.sim_state is not None and "sim" in snapshot:  # exact state copy, no replay
            b["t"][:], b["done"][:] = t, np.asarray(snapshot["done"])
            b["success"][:], b["sim"][:] = np.asarray(snapshot["success"]), np.asarray(snapshot["sim"])
            self._run("load_sim")
            return b["obs"].copy()
        b["log"][:] = actions
        self._run("restore")
        return b["obs"].copy()

    def render_frame(self, index: int = 0) -> np.ndarray:
        """RGB frame (H,W,3) of copy ``index``; the factory must build envs with render_mode="rgb_array"."""
        if index >= len(self._local.envs):
            raise EnvError(f"{self.env_id}: copy {index} lives in a worker; render with n_workers=1")
        frame = self._local.envs[index].render()
        if frame is None:
            raise EnvError(f"{self.env_id}: render() gave no frame; build the env with render_mode='rgb_array'")
        return np.asarray(frame)
