"""Adapters between marlrefine's :class:`VecEnv` and PettingZoo's ``ParallelEnv``.

:class:`VecEnvParallel` exposes one copy of any VecEnv (B = 1) through the
PettingZoo Parallel API, so that standard tooling (``parallel_api_test``,
wrappers, other trainers) can drive marlrefine's native envs.
"""

from __future__ import annotations

from typing import Any, Callable

import numpy as np
from pettingzoo import ParallelEnv

from marlrefine.envs.base import VecEnv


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
