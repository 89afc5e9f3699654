"""The walled ant's step: its floor-load bookkeeping and observations, before and now.

Three changes to ``envs.ant.WalledAnt``, with the same arithmetic:

- the floor load of each physics substep finds the leg geoms touching the floor through a
  per-geom lookup (``geom_sides``) instead of two ``np.isin`` calls a substep;
- ``step`` uses the observations MaMuJoCo's step has just built for the new state, instead of
  building them a second time;
- (2026-12-24) MaMuJoCo's per-agent observation builder and its action map, Python loops over
  the agents' joints and bodies, are replaced by the one gather + clip and the one scatter they
  amount to (``observation_gather``, ``action_scatter``).

Three ants step the same seeded random actions (a reset where an episode ends), alternated in
chunks in one process: the first with all three undone ("d80e7ca"), the second with the last
one undone (MaMuJoCo's own maps), the third as shipped. Steps per second, the speed-ups, and
whether every observation, reward and load was identical.

Usage: python benchmarks/ant_env.py [--steps 2000] [--chunks 4]
"""

import argparse
import time
import types

import mujoco
import numpy as np

from marlrefine.envs.ant import WalledAnt


def isin_floor_load(model, data, floor, left, right, force):
    """The floor load as it was: two ``np.isin`` calls on the contacts' other geoms."""
    n = data.ncon
    if n == 0:
        return 0.0, 0.0
    g1, g2 = data.contact.geom1[:n], data.contact.geom2[:n]
    other = np.where(g1 == floor, g2, np.where(g2 == floor, g1, -1))
    on_left, on_right = np.isin(other, left), np.isin(other, right)
    total_l = total_r = 0.0
    for c in np.flatnonzero(on_left | on_right):
        mujoco.mj_contactForce(model, data, int(c), force)
        if on_left[c]:
            total_l += force[0]
        else:
            total_r += force[0]
    return float(total_l), float(total_r)


def with_mamujoco_maps(env: WalledAnt) -> WalledAnt:
    """``env`` with MaMuJoCo's own observation builder and action map (the instance's overrides gone)."""
    for name in ("_get_obs", "map_local_actions_to_global_action"):
        env.env.__dict__.pop(name, None)
    return env


def as_before(env: WalledAnt) -> WalledAnt:
    """``env`` with the substeps' isin lookup, a second observation build per step and MaMuJoCo's maps."""
    with_mamujoco_maps(env)
    def substeps(sim, ctrl, n_frames):
        sim.data.ctrl[:] = ctrl
        best = np.zeros(2)
        for _ in range(n_frames):
            mujoco.mj_step(sim.model, sim.data)
            best = np.maximum(best, isin_floor_load(sim.model, sim.data, env.floor, env.left, env.right, env._force))
        mujoco.mj_rnePostConstraint(sim.model, sim.data)
        env.step_load = best

    env.sim._step_mujoco_simulation = types.MethodType(substeps, env.sim)
    env._observe = lambda base=None: WalledAnt._observe(env)  # builds MaMuJoCo's observations again
    return env


def run(env: WalledAnt, actions: np.ndarray, trace: list) -> float:
    t0 = time.perf_counter()
    for a in actions:
        obs, rewards, terms, truncs, _ = env.step({agent: a[k] for k, agent in enumerate(env.possible_agents)})
        trace.append((np.concatenate([obs[agent] for agent in env.possible_agents]), rewards[env.possible_agents[0]],
                      env.step_load.copy()))
        if any(terms.values()) or any(truncs.values()):
            env.reset(seed=0)
    return len(actions) / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--chunks", type=int, default=4)
    args = ap.parse_args()
    envs = {"d80e7ca": as_before(WalledAnt(reset_noise=0.0)), "maps": with_mamujoco_maps(WalledAnt(reset_noise=0.0)),
            "now": WalledAnt(reset_noise=0.0)}
    space = envs["now"].action_space(envs["now"].possible_agents[0])
    actions = np.random.default_rng(0).uniform(space.low, space.high, (args.steps, 2) + space.shape)
    traces: dict[str, list] = {name: [] for name in envs}
    rates: dict[str, list[float]] = {name: [] for name in envs}
    for env in envs.values():
        env.reset(seed=0)
    for chunk in np.array_split(actions, args.chunks):
        for name, env in envs.items():
            rates[name].append(run(env, chunk, traces[name]))
    now_trace = traces["now"]
    same = all(all(all(np.array_equal(x, y) for x, y in zip(a, b)) for a, b in zip(traces[name], now_trace))
               for name in ("d80e7ca", "maps"))
    before, maps, now = (float(np.median(rates[name])) for name in ("d80e7ca", "maps", "now"))
    print(f"WalledAnt, {args.steps} steps of seeded random actions, {args.chunks} alternated chunks:")
    print("| d80e7ca (isin, observations built twice, MaMuJoCo's maps) | MaMuJoCo's maps | now "
          "| now / MaMuJoCo's maps | now / d80e7ca | identical steps |")
    print("|---|---|---|---|---|---|")
    print(f"| {before:,.0f} steps/s | {maps:,.0f} steps/s | {now:,.0f} steps/s | {now / maps:.2f} x "
          f"| {now / before:.2f} x | {same} |")


if __name__ == "__main__":
    main()
