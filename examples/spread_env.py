"""A third-party env as a plug-in: MPE2's ``simple_spread_v4`` (three agents cover three
landmarks; Farama's MPE2 package, none of our code), for the README walk-through.

The uncertain initial conditions are the agents' start positions. The landmarks are fixed, so
that an evaluation's episode seed does not move them: what BO searches is the parameters alone
(docs/own-env.md, "Every evaluation gets its own episode seed"). ``examples/spread.toml`` names
the factory; ``pip install mpe2`` first.
"""

import numpy as np

from marlrefine.envs import ParamSpace
from marlrefine.envs.pettingzoo import ParallelEnvVec

LANDMARKS = np.array([[-0.5, 0.5], [0.5, 0.5], [0.0, -0.5]])
COVERED = 0.2  # a landmark counts as covered with an agent this close


def _spread(horizon: int):
    from mpe2 import simple_spread_v4

    return lambda: simple_spread_v4.parallel_env(N=3, max_cycles=horizon, continuous_actions=False)


def set_start(env, params: np.ndarray) -> dict:
    """Agents at the three (x, y) of ``params``, at rest; the fixed landmarks; the fresh observations.

    MPE2's contact force divides by the agents' distance, so two agents on one point (a start on
    the box's corner, say) would make every observation NaN: a later agent on an earlier one's
    point is moved 1e-6 along x."""
    world = env.unwrapped.world
    placed: list[np.ndarray] = []
    for k, agent in enumerate(world.agents):
        pos = np.array(params[2 * k: 2 * k + 2], dtype=float)
        while any(np.array_equal(pos, q) for q in placed):
            pos[0] += 1e-6
        placed.append(pos)
        agent.state.p_pos = pos
        agent.state.p_vel = np.zeros(2)
    for landmark, pos in zip(world.landmarks, LANDMARKS):
        landmark.state.p_pos = pos.copy()
    scenario = env.unwrapped.scenario
    return {agent.name: scenario.observation(agent, world).astype(np.float32) for agent in world.agents}


def spread_signals(env) -> dict:
    """dist (M, M): between agents (the diagonal is never read); radius (M,): distance from the
    centre; uncovered: landmarks without an agent within COVERED."""
    pos = np.array([a.state.p_pos for a in env.unwrapped.world.agents])
    dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    to_landmark = np.linalg.norm(LANDMARKS[:, None] - pos[None], axis=-1).min(axis=1)
    return {"dist": dist, "radius": np.linalg.norm(pos, axis=1), "uncovered": float((to_landmark > COVERED).sum())}


def make_spread(num_envs: int, horizon: int = 25, render_mode: str | None = None, n_workers: int = 1) -> ParallelEnvVec:
    """The factory: ``factory(num_envs, **[env] options) -> VecEnv``."""
    return ParallelEnvVec(_spread(horizon), num_envs=num_envs, horizon=horizon, env_id="spread",
                          param_space=ParamSpace([f"{c}{k}" for k in range(3) for c in "xy"], [-1.0] * 6, [1.0] * 6),
                          set_params=set_start, signals=spread_signals,
                          signal_shapes={"dist": "pair", "radius": "agent", "uncovered": "global"},
                          success=lambda env, by_horizon: spread_signals(env)["uncovered"] == 0,
                          n_workers=n_workers)
