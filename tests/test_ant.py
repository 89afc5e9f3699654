"""Multi-agent Ant in the walled corridor: stock identity, walls, the start edit, exact replay,
sharded identity, the PettingZoo API test and the spec signals."""

import numpy as np
import pytest

pytest.importorskip("gymnasium_robotics", reason="the ant needs the mujoco extra: pip install -e '.[mujoco]'")


from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config  # noqa: E402
from marlrefine.envs import EnvError, make_env  # noqa: E402
from marlrefine.envs.ant import WalledAnt, _mamujoco  # noqa: E402


def random_actions(n, B, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, (B, 2, 4)).astype(np.float32) for _ in range(n)]


def test_walls_untouched_give_stock_ant_bit_for_bit():
    """Stock MaMuJoCo Ant 2x4 and ours (walls, substep-by-substep stepping, load recording)
    give the same observations and rewards; ours only appends 3 wall numbers."""
    stock = _mamujoco().parallel_env("Ant", "2x4", max_episode_steps=1000)
    ours = WalledAnt()
    o1, _ = stock.reset(seed=3)
    o2, _ = ours.reset(seed=3)
    assert all(np.array_equal(o1[a], o2[a][:-3]) for a in stock.possible_agents)
    rng = np.random.default_rng(0)
    load = 0.0
    for _ in range(60):
        act = {a: rng.uniform(-1, 1, 4).astype(np.float32) for a in stock.possible_agents}
        s1, s2 = stock.step(act), ours.step(act)
        for a in stock.possible_agents:
            assert np.array_equal(s1[0][a], s2[0][a][:-3]) and s1[1][a] == s2[1][a]
        load = max(load, ours.step_load.min())
        if not stock.agents:
            break
    assert load > 1.0  # both sides' legs carried the ant at some step


def test_the_observation_gather_and_action_scatter_are_mamujocos_own_maps_bit_for_bit():
    """Ours replaces MaMuJoCo's per-agent observation builder and action map by one gather+clip
    and one scatter; over random episodes both give exactly what MaMuJoCo's own methods give,
    including the clipped contact forces."""
    from gymnasium_robotics.envs.multiagent_mujoco.mujoco_multi import MultiAgentMujocoEnv

    env = WalledAnt()
    assert env._obs_gather is not None and env._action_slots is not None  # the fast maps are in use
    index, low, high, _ = env._obs_gather
    rng = np.random.default_rng(1)
    env.reset(seed=1)
    clipped = 0
    for t in range(600):
        act = {a: rng.uniform(-1, 1, 4).astype(np.float32) for a in env.possible_agents}
        ours, stock = env._global_action(act), MultiAgentMujocoEnv.map_local_actions_to_global_action(env.env, act)
        assert ours.dtype == stock.dtype and np.array_equal(ours, stock)
        env.step(act)
        ours, stock = env._mamujoco_obs(), MultiAgentMujocoEnv._get_obs(env.env)
        assert all(ours[a].dtype == stock[a].dtype and np.array_equal(ours[a], stock[a]) for a in stock)
        d = env.sim.data
        source = np.concatenate([d.qpos, d.qvel, d.cfrc_ext.ravel()])[index]
        clipped += int(((source > high) | (source < low)).sum())
        if not env.agents:
            env.reset(seed=t)
    assert clipped > 0  # the clip bounds were exercised
    nan = {a: np.full(4, np.nan, np.float32) for a in env.possible_agents}
    with pytest.raises(EnvError, match="NaN action"):
        env.step(nan)


def test_agent0_drives_the_left_legs_and_sees_its_own_wall():
    env = WalledAnt()
    env.reset(seed=0)
    assert len(env.left) == len(env.right) == 6  # 2 legs x 3 geoms per side
    obs = env.set_start(0.5, 1.0, 0.2, -0.4)
    assert env.torso_xy() == (0.5, 1.0) and env.sim.data.qvel[1] == -0.4
    np.testing.assert_allclose(obs["agent_0"][-3:], [4.0, 6.0, -0.4], rtol=1e-6)
    np.testing.assert_allclose(obs["agent_1"][-3:], [6.0, 4.0, 0.4], rtol=1e-6)
    # agent_0's actuators are hip_1, ankle_1, hip_2, ankle_2 (joints of the +y legs): against a
    # zero action from the same state, its action moves those joints, hardly the others
    joints = []
    for a0 in (np.zeros(4, np.float32), np.ones(4, np.float32)):
        env.reset(seed=0)
        env.step({"agent_0": a0, "agent_1": np.zeros(4, np.float32)})
        joints.append(env.sim.data.qpos[7:].copy())
    moved = np.abs(joints[1] - joints[0])
    assert moved[:4].sum() > 20 * moved[4:].sum()


def test_a_push_towards_the_wall_stops_at_it():
    env = WalledAnt(half_width=3.0)
    env.reset(seed=1)
    env.set_start(0.0, 2.0, 0.0, 6.0)  # 6 m/s towards the +y wall, 1 m away
    ys = []
    for _ in range(20):
        env.step({a: np.zeros(4, np.float32) for a in env.possible_agents})
        ys.append(env.torso_xy()[1])
    assert max(ys) < 3.0 - 0.2  # the torso sphere (radius 0.25) never passes the wall face


def test_start_parameters_set_the_torso_and_the_signals():
    env = make_env("ant", 2)
    params = np.array([[0.5, -1.0, 0.0, 1.0], [-0.3, 0.8, -1.0, 0.0]])
    env.reset(seed=[4, 4], params=params)
    sig = env.signals()
    np.testing.assert_allclose(sig["x"], [0.5, -0.3])
    np.testing.assert_allclose(sig["wall_margin"], [[6.0, 4.0], [4.2, 5.8]])
    assert (sig["up_z"] > 0.95).all() and (sig["load_left"] > 1).all() and (sig["load_right"] > 1).all()
    with pytest.raises(EnvError, match="half_width > position_bound"):
        make_env("ant", 1, position_bound=6.0)


def test_without_reset_noise_the_parameters_alone_decide_the_episode():
    env = make_env("ant", 2, horizon=30, reset_noise=0.0)
    params = np.array([[0.3, -0.5, 0.2, 0.1]] * 2)
    first = env.reset(seed=[1, 2], params=params)
    assert np.array_equal(first[0], first[1])
    for a in random_actions(30, 1, seed=4):
        obs = env.step(np.repeat(a, 2, axis=0))[0]
    assert np.array_equal(obs[0], obs[1])
    noisy = make_env("ant", 2, horizon=30)
    assert not np.array_equal(*noisy.reset(seed=[1, 2], params=params))


def test_snapshot_restore_is_exact_without_replay_and_sharding_changes_nothing():
    """A MuJoCo state snapshot, restored (also into another env whose copies did something else),
    continues bit for bit as the original and as the seed/params/actions replay; with 1 or 2 workers."""
    acts = random_actions(40, 4, seed=2)
    runs = []
    for workers in (1, 2):
        env = make_env("ant", 4, horizon=60, n_workers=workers)
        env.reset(seed=[1, 2, 3, 4], params=np.array([[0.1, 0.2, 0.3, -0.4]] * 4))
        for a in acts[:15]:
            env.step(a)
        snap, at_snap = env.snapshot(), env.signals()
        trace = [env.step(a) for a in acts[15:]]
        sig = env.signals()
        other = make_env("ant", 4, horizon=60, n_workers=workers)
        other.reset(seed=9, params=np.zeros((4, 4)))
        other.step(acts[0])
        for target in (env, other):
            obs0 = target.restore(snap)
            assert all(np.array_equal(at_snap[k], target.signals()[k]) for k in at_snap)
            again = [target.step(a) for a in acts[15:]]
            assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) and np.array_equal(x[2], y[2])
                       for x, y in zip(trace, again, strict=True))
            assert all(np.array_equal(sig[k], target.signals()[k]) for k in sig)
        replayed = {k: v for k, v in snap.items() if k not in ("sim", "done", "success")}
        assert np.array_equal(env.restore(replayed), obs0)  # the replay path reaches the same state
        assert all(np.array_equal(x[0], env.step(a)[0]) for x, a in zip(trace, acts[15:], strict=True))
        runs.append([x[0] for x in trace])
        env.close()
        other.close()
    assert all(np.array_equal(x, y) for x, y in zip(*runs, strict=True))


def test_pettingzoo_parallel_api(strict_api_test):
    strict_api_test(WalledAnt(horizon=50), num_cycles=60)


def test_config_specs_parse_on_the_ant_signals():
    cfg = load_config("configs/ant.toml")
    env = env_from(cfg, 2, n_workers=1)
    env.reset(seed=0, params=np.zeros((2, 4)))
    sig = {k: v[:, None] for k, v in env.signals().items()}
    for spec in specs_from(cfg):
        assert spec.satisfied(sig, np.ones(2, dtype=int)).all()  # a standing ant in the middle is safe
