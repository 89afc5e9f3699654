"""A plug-in env outside the package: two carts on a line, as an ``[env] factory``.

``examples/carts.toml`` names it (``factory = "carts_env:make_carts"``); run ``marlrefine`` from
the directory that holds this file (or install it) and every command builds the env from it.
"""

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marlrefine.envs import ParamSpace
from marlrefine.envs.pettingzoo import ParallelEnvVec


class Carts(ParallelEnv):
    """Cart 0 starts at x0, cart 1 at x1; each moves by 0.5·action; both want to reach x = 10."""

    metadata = {"name": "carts_v0"}

    def __init__(self):
        self.possible_agents = ["cart_0", "cart_1"]
        self.x = np.zeros(2)

    def observation_space(self, agent):
        return spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)

    def action_space(self, agent):
        return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def _obs(self):
        return {a: np.array([self.x[m] / 10, (self.x[1 - m] - self.x[m]) / 10], np.float32)
                for m, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        self.agents = list(self.possible_agents)
        self.x = np.array([0.0, 2.0])
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        for m, a in enumerate(self.possible_agents):
            self.x[m] += 0.5 * float(np.clip(actions[a][0], -1, 1))
        done = bool((self.x >= 10).all())
        obs, reward = self._obs(), {a: 0.1 * float(actions[a][0]) for a in self.agents}
        terminations = {a: done for a in self.agents}
        truncations = {a: False for a in self.agents}
        self.agents = [] if done else self.agents
        return obs, reward, terminations, truncations, {a: {} for a in self.possible_agents}


def set_start(env: Carts, params: np.ndarray) -> dict:
    """The uncertain start (x0, x1), imposed after reset; the fresh observations."""
    env.x = np.array(params, dtype=float)
    return env._obs()


def cart_signals(env: Carts) -> dict:
    """x per agent (M,), dist per pair (M, M; the diagonal is never read: mutual specs skip i = j)."""
    return {"x": env.x.copy(), "dist": np.abs(env.x[:, None] - env.x[None, :])}


def make_carts(num_envs: int, horizon: int = 40, render_mode: str | None = None) -> ParallelEnvVec:
    """The factory: ``factory(num_envs, **[env] options) -> VecEnv``."""
    return ParallelEnvVec(Carts, num_envs=num_envs, horizon=horizon, env_id="carts",
                          param_space=ParamSpace(["x0", "x1"], [0.0, 0.4], [1.0, 3.0]),
                          set_params=set_start, signals=cart_signals,
                          signal_shapes={"x": "agent", "dist": "pair"},
                          success=lambda env, by_horizon: bool((env.x >= 10).all()))
