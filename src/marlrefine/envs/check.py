"""``check_vec_env``: does an env keep the :class:`~marlrefine.envs.base.VecEnv` contract?

In the spirit of PettingZoo's ``parallel_api_test``: each check raises :class:`EnvCheckError`
with one line naming the problem and the fix. What falsification and refinement rely on:

* the spaces: a Box observation, a Discrete or 1-D Box action, the same for every agent;
* shapes: observations (B,M,O), rewards (B,M), done and ``info["success"]``/``["truncated"]`` (B,),
  every declared signal as its kind says (global (B,), agent (B,M), pair (B,M,M)), no undeclared one;
* the parameters reach the state: two starts with other params and the same seed differ in what
  ``reset`` returns where they differ in the signals (else ``set_params`` returned nothing, or
  the observations were taken before the parameters were set);
* determinism: the same seed, params and actions give the same observations, rewards and signals;
* snapshot/restore: stepping on from a restored snapshot replays the steps taken from it.
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from marlrefine.envs.base import SIGNAL_KINDS, EnvError, VecEnv


class EnvCheckError(EnvError):
    """An env breaks the VecEnv contract (the message names the check and the fix)."""


CHECK_STEPS = 8  # steps of each rollout compared


def _random_actions(env: VecEnv, rng: np.random.Generator) -> np.ndarray:
    B, M, space = env.num_envs, env.n_agents, env.action_space
    if isinstance(space, spaces.Discrete):
        return rng.integers(0, int(space.n), size=(B, M))
    return rng.uniform(space.low, space.high, size=(B, M) + space.shape).astype(space.dtype)


def _expect(cond: bool, message: str) -> None:
    if not cond:
        raise EnvCheckError(message)


def _check_spaces(env: VecEnv) -> None:
    _expect(isinstance(env.observation_space, spaces.Box),
            f"observation_space is {type(env.observation_space).__name__}; use a gymnasium Box (flatten dict observations)")
    act = env.action_space
    _expect(isinstance(act, spaces.Discrete) or (isinstance(act, spaces.Box) and len(act.shape) == 1),
            f"action_space is {act}; use Discrete or a 1-D Box")
    if isinstance(act, spaces.Box):
        _expect(bool(np.all(np.isfinite(act.low)) and np.all(np.isfinite(act.high))),
                "action_space has infinite bounds; give the Box finite low/high (the policy squashes into them)")
    _expect(env.n_agents >= 1 and len(env.agent_names) == env.n_agents,
            f"n_agents is {env.n_agents} but agent_names has {len(env.agent_names)} names")
    for name, kind in env.signal_shapes.items():
        _expect(kind in SIGNAL_KINDS, f"signal_shapes['{name}'] is {kind!r}; use one of {', '.join(SIGNAL_KINDS)}")


def _check_signals(env: VecEnv, when: str) -> dict[str, np.ndarray]:
    sig = env.signals()
    B, M = env.num_envs, env.n_agents
    extra = sorted(set(sig) - set(env.signal_shapes))
    if extra:
        raise EnvCheckError(f"signals() {when} returned '{extra[0]}', which signal_shapes does not declare; "
                            f"declare its kind")
    want = {"global": (B,), "agent": (B, M), "pair": (B, M, M)}
    for name, kind in env.signal_shapes.items():
        _expect(name in sig, f"signals() {when} has no '{name}', which signal_shapes declares")
        shape = np.shape(sig[name])
        _expect(shape == want[kind], f"signal '{name}' {when} has shape {shape}, but kind '{kind}' needs {want[kind]} "
                                     f"(B={B}, M={M}); fix the signal or its kind")
    return sig


def _rollout(env: VecEnv, seeds: np.ndarray, params: np.ndarray, actions: list[np.ndarray]) -> list[tuple]:
    obs = env.reset(seed=seeds, params=params)
    out = [(np.asarray(obs), None, _check_signals(env, "after reset"))]
    for a in actions:
        obs, reward, _, _ = env.step(a)
        out.append((np.asarray(obs), np.asarray(reward), env.signals()))
    return out


def _same(a: list[tuple], b: list[tuple]) -> str | None:
    """The first difference between two rollouts, in words (None: equal)."""
    for t, ((oa, ra, sa), (ob, rb, sb)) in enumerate(zip(a, b)):
        if not np.array_equal(oa, ob):
            return f"observations at step {t}"
        if ra is not None and not np.array_equal(ra, rb):
            return f"rewards at step {t}"
        for k in sa:
            if not np.array_equal(np.asarray(sa[k]), np.asarray(sb[k])):
                return f"signal '{k}' at step {t}"
    return None


def check_vec_env(env: VecEnv, seed: int = 0) -> list[str]:
    """Run every check on ``env`` (it is reset and stepped); the list of checks passed, or
    :class:`EnvCheckError` at the first problem."""
    passed = []
    _check_spaces(env)
    passed.append("spaces")
    B, M = env.num_envs, env.n_agents
    O = int(np.prod(env.observation_space.shape))
    rng = np.random.default_rng(seed)
    space = env.param_space
    params = space.sample(B, rng)
    seeds = np.arange(B, dtype=np.int64) + seed
    obs = np.asarray(env.reset(seed=seeds, params=params))
    _expect(obs.shape == (B, M, O), f"reset returned observations of shape {obs.shape}; expected (B, M, O) = {(B, M, O)}")
    _expect(bool(np.isfinite(obs).all()), "reset returned non-finite observations")
    _check_signals(env, "after reset")
    state = np.asarray(env.state())
    _expect(state.shape == (B, env.state_dim), f"state() has shape {state.shape}; expected (B, state_dim) = "
                                              f"{(B, env.state_dim)}")
    actions = [_random_actions(env, rng) for _ in range(CHECK_STEPS)]
    obs, reward, done, info = env.step(actions[0])
    _expect(np.shape(obs) == (B, M, O), f"step returned observations of shape {np.shape(obs)}; expected {(B, M, O)}")
    _expect(np.shape(reward) == (B, M), f"step returned rewards of shape {np.shape(reward)}; expected (B, M) = {(B, M)} "
                                        f"(one reward per agent)")
    _expect(np.shape(done) == (B,), f"step returned done of shape {np.shape(done)}; expected (B,) = {(B,)}")
    for key in ("success", "truncated"):
        _expect(key in info and np.shape(info[key]) == (B,),
                f"step's info needs '{key}' of shape (B,) = {(B,)}, got {np.shape(info.get(key))}")
    _check_signals(env, "after a step")
    passed.append("shapes")
    # the parameters reach what reset returns: two drawn starts side by side, the same seed
    lo_hi = params[np.arange(B) % min(B, 2)]
    same_seed = np.zeros(B, np.int64) + seed
    obs = np.asarray(env.reset(seed=same_seed, params=lo_hi))
    sig = env.signals()
    if B >= 2 and not np.array_equal(lo_hi[0], lo_hi[1]):
        differs = any(not np.array_equal(np.asarray(v)[0], np.asarray(v)[1]) for v in sig.values())
        _expect(not differs or not np.array_equal(obs[0], obs[1]),
                "reset's observations do not change with the params while the signals do: the observations are "
                "stale (a PettingZoo set_params must return the fresh observations {agent: obs}, not None)")
    passed.append("params")
    first = _rollout(env, seeds, params, actions)
    second = _rollout(env, seeds, params, actions)
    diff = _same(first, second)
    _expect(diff is None, f"not deterministic: the same seeds, params and actions gave different {diff}; seed every "
                          f"random draw from reset's seed")
    passed.append("determinism")
    env.reset(seed=seeds, params=params)
    half = CHECK_STEPS // 2
    for a in actions[:half]:
        env.step(a)
    snap = env.snapshot()
    after = [(np.asarray(o), np.asarray(r), env.signals()) for o, r, _, _ in (env.step(a) for a in actions[half:])]
    env.restore(snap)
    again = [(np.asarray(o), np.asarray(r), env.signals()) for o, r, _, _ in (env.step(a) for a in actions[half:])]
    diff = _same(after, again)
    _expect(diff is None, f"snapshot/restore does not replay: stepping on from a restored snapshot gave different "
                          f"{diff}; snapshot() must capture the whole simulator state")
    passed.append("snapshot/restore")
    return passed


__all__ = ["EnvCheckError", "check_vec_env"]
