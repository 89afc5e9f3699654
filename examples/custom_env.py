"""Plug your own PettingZoo ParallelEnv into marlrefine (README "Your own environment").

Two carts on a line must both reach x = 10 without bumping into each other. The uncertain
initial conditions are the carts' start positions; the specs read the signals below.
"""

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from marlrefine.envs import ParamSpace
from marlrefine.envs.pettingzoo import ParallelEnvVec
from marlrefine.specs import Spec


class Carts(ParallelEnv):
    metadata = {"name": "carts_v0"}

    def __init__(self):
        self.possible_agents = ["cart_0", "cart_1"]
        self.x = np.zeros(2)

    def observation_space(self, agent):
        return spaces.Box(-np.inf, np.inf, shape=(2,), dtype=np.float32)

    def action_space(self, agent):
        return spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float32)

    def _obs(self):
        return {a: np.array([self.x[m], self.x[1 - m] - self.x[m]], np.float32)
                for m, a in enumerate(self.possible_agents)}

    def reset(self, seed=None, options=None):
        self.agents = list(self.possible_agents)
        self.x = np.array([0.0, 2.0])
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        for m, a in enumerate(self.possible_agents):
            self.x[m] += 0.5 * float(actions[a][0])
        done = bool((self.x >= 10).all())
        obs, reward = self._obs(), {a: -0.1 for a in self.agents}
        terminations = {a: done for a in self.agents}
        truncations = {a: False for a in self.agents}
        self.agents = [] if done else self.agents
        return obs, reward, terminations, truncations, {a: {} for a in self.possible_agents}


def set_start(env: Carts, params: np.ndarray) -> dict:
    """Impose the uncertain initial conditions after reset; return the fresh observations."""
    env.x = np.array(params, dtype=float)
    return env._obs()


def cart_signals(env: Carts) -> dict:
    """Spec signals of one copy: (M,) per agent, (M,M) per pair, scalars global."""
    d = np.abs(env.x[:, None] - env.x[None, :])
    np.fill_diagonal(d, 1e3)
    return {"x": env.x.copy(), "dist": d}


def make_carts(num_envs: int, horizon: int = 50, render_mode: str | None = None) -> ParallelEnvVec:
    """The factory ``[env] factory = "custom_env:make_carts"`` names (examples/carts.toml)."""
    return ParallelEnvVec(Carts, num_envs=num_envs, horizon=horizon, env_id="carts",
                          param_space=ParamSpace(["x0", "x1"], [0, 1], [1, 3]),
                          set_params=set_start, signals=cart_signals,
                          signal_shapes={"x": "agent", "dist": "pair"},
                          success=lambda env, by_horizon: bool((env.x >= 10).all()))


if __name__ == "__main__":
    env = make_carts(4)
    apart = Spec("apart", "mutual", "always(dist[i,j] > 0.5)")
    obs = env.reset(seed=0)  # params drawn from the ParamSpace
    trace = [env.signals()]
    for _ in range(50):
        obs, reward, done, info = env.step(np.ones((4, 2, 1), np.float32))
        trace.append(env.signals())
    signals = {k: np.stack([s[k] for s in trace], axis=1) for k in trace[0]}
    print("obs", obs.shape, "done", done.tolist(), "apart:", apart.robustness(signals).round(2).tolist())
