"""CACC platoon: bicycle model, snapshot/restore, PettingZoo API, signals on a constructed collision."""

import math

import numpy as np
import pytest

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.envs import EnvError, make_env
from marlrefine.envs.cacc import (
    ACCEL_LAG,
    CACC,
    CAR_LENGTH,
    DT,
    L_F,
    L_R,
    STEER_LAG,
    actuator_step,
    as_parallel_env,
    bicycle_step,
    make_path,
)
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.evaluate import rollout_outcomes


def test_bicycle_step_matches_hand_computation():
    state = np.array([1.0, 2.0, 0.3, 5.0])
    a, delta = 1.5, 0.2
    beta = math.atan(L_R / (L_F + L_R) * math.tan(delta))
    want = [1.0 + 5.0 * math.cos(0.3 + beta) * DT, 2.0 + 5.0 * math.sin(0.3 + beta) * DT,
            0.3 + 5.0 / L_R * math.sin(beta) * DT, 5.0 + 1.5 * DT]
    np.testing.assert_allclose(bicycle_step(state, a, delta), want, rtol=1e-12)
    # straight ahead, braking never reverses
    np.testing.assert_allclose(bicycle_step(np.array([0, 0, 0, 0.1]), -3.0, 0.0), [0.01, 0, 0, 0.0])


def test_actuator_lags_by_hand_and_the_env_applies_them():
    assert actuator_step(0.0, -3.0, 0.5) == pytest.approx(-3.0 * DT / 0.5)  # 0.2 of the way per 0.1 s step
    assert actuator_step(1.0, -3.0, 0.0) == -3.0  # no lag: the command acts at once
    env = CACC(1)
    env.reset(params=np.zeros((1, 4)))
    v0 = env.signals()["speed"][0].copy()
    act = np.zeros((1, 3, 2), np.float32)
    act[0, :, 0] = -3.0
    env.step(act)
    a1 = -3.0 * DT / ACCEL_LAG
    np.testing.assert_allclose(env.signals()["speed"][0], v0 + a1 * DT)
    env.step(act)
    a2 = a1 + (-3.0 - a1) * DT / ACCEL_LAG
    np.testing.assert_allclose(env.signals()["speed"][0], v0 + (a1 + a2) * DT)
    obs = env.step(act)[0]
    assert obs[0, 0, 10] == pytest.approx((a2 + (-3.0 - a2) * DT / ACCEL_LAG) / 3, rel=1e-6)
    assert STEER_LAG > 0 and obs[0, 0, 11] == 0.0  # no steering commanded


def test_full_braking_just_avoids_the_worst_start():
    """Middle car 0.5 m behind the front car and 1 m/s faster: braking at once leaves ~6 cm."""
    env = CACC(1)
    env.reset(params=np.array([[5.0, 0.0, 1.0, 0.0]]))
    act = np.zeros((1, 3, 2), np.float32)
    act[0, 1:, 0] = -3.0
    gaps = []
    for _ in range(30):
        env.step(act)
        gaps.append(env.signals()["gap"][0, 0, 1])
    assert 0.0 < min(gaps) < 0.1
    late = CACC(1)  # two steps of hesitation and it collides
    late.reset(params=np.array([[5.0, 0.0, 1.0, 0.0]]))
    for k in range(30):
        act[0, 1, 0] = 0.0 if k < 2 else -3.0
        done = late.step(act)[2]
    assert done[0]


def test_path_has_curves_and_constant_spacing():
    pts, heads = make_path()
    steps = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    np.testing.assert_allclose(steps, 0.5, atol=5e-3)  # arcs: n chords of about 0.5 m
    assert heads.max() == pytest.approx(np.pi / 2) and heads[-1] == pytest.approx(0.0, abs=1e-9)


def drive(env, steps, rng):
    out = []
    for _ in range(steps):
        a = rng.uniform(env.action_space.low, env.action_space.high, size=(env.num_envs, 3, 2)).astype(np.float32)
        out.append(env.step(a))
    return out


def test_snapshot_restore_exact_and_deterministic():
    env = CACC(8)
    env.reset(seed=3)
    rng = np.random.default_rng(0)
    drive(env, 20, rng)
    snap = env.snapshot()
    state = rng.bit_generator.state
    first = drive(env, 30, rng)
    env.restore(snap)
    rng.bit_generator.state = state
    second = drive(env, 30, rng)
    for (o1, r1, d1, _), (o2, r2, d2, _) in zip(first, second, strict=True):
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
    a, b = CACC(2), CACC(2)
    p = np.array([[2.0, 1.0, 0.5, -0.5], [0.0, 0.0, 0.0, 0.0]])
    assert np.array_equal(a.reset(params=p), b.reset(params=p))


def test_a_finished_copy_stays_frozen_while_the_live_ones_step_as_in_a_batch_of_their_own():
    """Only the live copies move: a copy that collided keeps its observation, state and signals
    and gets reward 0, and the other copies step bit for bit as they do in a batch without it."""
    p = np.array([[5.0, 0.0, 1.0, 0.0], [1.0, 1.0, 0.0, 0.0], [2.0, 0.5, -0.5, 0.5]])
    env, alone = CACC(3), CACC(2)
    env.reset(params=p)
    alone.reset(params=p[1:])
    rng = np.random.default_rng(0)
    frozen = None
    for _ in range(40):
        a = rng.uniform(env.action_space.low, env.action_space.high, size=(3, 3, 2)).astype(np.float32)
        a[0, 1, 0] = 2.0  # the middle car of copy 0 drives into the front car
        obs, reward, done, _ = env.step(a)
        obs_alone, reward_alone, done_alone, _ = alone.step(a[1:])
        assert np.array_equal(obs[1:], obs_alone) and np.array_equal(reward[1:], reward_alone)
        assert np.array_equal(done[1:], done_alone)
        if frozen is not None:
            assert done[0] and np.array_equal(obs[0], frozen[0]) and (reward[0] == 0).all()
            assert np.array_equal(env.state()[0], frozen[1])
            assert all(np.array_equal(v[0], frozen[2][k]) for k, v in env.signals().items())
        elif done[0]:
            frozen = obs[0].copy(), env.state()[0].copy(), {k: v[0].copy() for k, v in env.signals().items()}
    assert frozen is not None and not done[1:].all()


def test_reset_copies_matches_the_contracts_reference_reset_of_every_copy():
    """CACC's own reset_copies (only the copies restarted are computed) leaves every array as the
    VecEnv default does (reset all, put the others back from a snapshot), bit for bit."""
    from marlrefine.envs.base import VecEnv

    own, reference = CACC(5), CACC(5)
    for env in (own, reference):
        env.reset(seed=1)
        drive(env, 25, np.random.default_rng(0))
    index, params = np.array([3, 0]), np.array([[4.0, 2.0, 0.5, -1.0], [0.0, 3.0, -1.0, 1.0]])
    obs = own.reset_copies(index, np.array([7, 8]), params)
    assert np.array_equal(obs, VecEnv.reset_copies(reference, index, np.array([7, 8]), params))
    for k, v in own.snapshot().items():
        assert np.array_equal(v, reference.snapshot()[k]), k
    assert np.array_equal(own.state(), reference.state())
    assert all(np.array_equal(v, reference.signals()[k]) for k, v in own.signals().items())
    with pytest.raises(EnvError, match="invalid initial parameters"):
        own.reset_copies(np.array([1]), np.array([0]), np.array([[9.0, 0.0, 0.0, 0.0]]))


def test_parallel_env_passes_pettingzoo_api_test(strict_api_test):
    strict_api_test(as_parallel_env(horizon=60), num_cycles=80)


def test_signals_and_specs_on_a_constructed_collision():
    cfg = load_config("configs/cacc.toml")
    specs = {s.name: s for s in specs_from(cfg)}
    env = CACC(2)
    env.reset(params=np.array([[5.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 0.0]]))  # middle car 0.5 m behind the front
    sig0 = env.signals()
    assert sig0["gap"][0, 0, 1] == pytest.approx(10.0 - 5.0 - CAR_LENGTH) and sig0["min_gap"][0] == pytest.approx(0.5)
    trace = [sig0]
    # front brakes hard, middle accelerates: contact within a few steps, and the episode ends
    act = np.zeros((2, 3, 2), np.float32)
    act[:, 0, 0], act[:, 1, 0] = -3.0, 2.0
    for _ in range(10):
        _, r, done, info = env.step(act)
        trace.append(env.signals())
        if done[0]:
            break
    assert done[0] and not info["success"][0] and not done[1]
    assert (r[0] < -99).all()  # the collision cost reaches every car
    S = {k: np.stack([s[k] for s in trace], 1) for k in trace[0]}
    assert not specs["collision"].satisfied(S)[0] and specs["collision"].satisfied(S)[1]
    att = specs["collision"].agent_satisfied(S)[0, -1]
    assert att.tolist() == [False, False, True]  # front and middle touched, rear did not
    assert specs["path"].satisfied(S).all() and specs["moving"].satisfied(S).all()
    # a stopped platoon with positive gaps violates the global spec
    stopped = {**S, "min_speed": np.zeros_like(S["min_speed"]), "min_gap": np.ones_like(S["min_gap"])}
    assert not specs["moving"].satisfied(stopped).any()


def test_bad_params_and_actions():
    env = make_env("cacc", 2)
    with pytest.raises(EnvError, match="mid_offset"):
        env.reset(params=np.array([[6.0, 0, 0, 0], [0, 0, 0, 0]]))
    env.reset(seed=0)
    with pytest.raises(EnvError, match=r"actions must have shape \(2, 3, 2\)"):
        env.step(np.zeros((2, 3), np.float32))


def test_reward_weights_change_only_their_terms():
    """``lateral_weight`` and ``speed_weight`` scale the reward's tracking terms: on the same
    start and actions, the rewards differ by exactly (Δw_lat)·|lateral error| + (Δw_speed)·|v_target - v|,
    and the trajectory is the same."""
    p = np.array([[2.0, 1.0, 0.5, -0.5], [4.0, 0.0, -1.0, 1.0]])
    default, other = CACC(2), make_env("cacc", 2, lateral_weight=3.0, speed_weight=0.5)
    default.reset(params=p)
    other.reset(params=p)
    rng = np.random.default_rng(1)
    for _ in range(20):
        a = rng.uniform(default.action_space.low, default.action_space.high, size=(2, 3, 2)).astype(np.float32)
        obs, reward, _, _ = default.step(a)
        obs_other, reward_other, _, _ = other.step(a)
        assert np.array_equal(obs, obs_other)
        lateral = default.signals()["path_error"]
        speed_error = np.abs(default.v_target - default.signals()["speed"])
        np.testing.assert_allclose(reward - reward_other, 2.0 * lateral + 0.4 * speed_error, rtol=1e-9, atol=1e-12)


def test_bad_reward_weights_are_refused_in_one_line():
    for options, message in (({"lateral_weight": -1.0}, "lateral_weight and speed_weight are reward weights"),
                             ({"speed_weight": float("nan")}, "option 'speed_weight' must be a finite number")):
        with pytest.raises(EnvError, match=message):
            make_env("cacc", 1, **options)


def test_the_three_spec_policy_fails_each_spec_where_its_campaign_did():
    """policies/cacc_three (configs/cacc_three.toml) leaves the path from every start it does not
    collide from, stops a car from some and collides in the close-and-fast corner; the shipped
    policies/cacc fails only there."""
    cfg = load_config("configs/cacc_three.toml")
    names = ("mid_offset", "rear_offset", "mid_speed", "rear_speed")
    starts = np.array([[4.98, 2.62, 0.99, -0.17],  # seed 0's lowest collision counterexample (rounded)
                       [3.05, 2.73, -0.76, 0.18],  # its lowest `moving` one: a car stops at step ~219
                       [2.5, 1.5, 0.0, 0.0]])  # the box's centre
    env = env_from(cfg, len(starts))
    assert env.param_space.names == names
    violated = {}
    for policy_dir in ("policies/cacc_three", "policies/cacc"):
        policy = load_checkpoint(policy_dir)[0]
        out = rollout_outcomes(env, policy, specs_from(cfg), starts, np.zeros(len(starts), dtype=np.int64))
        violated[policy_dir] = {name: o.violated.tolist() for name, o in out.specs.items()}
    env.close()
    # the collision (step 7) ends its episode before the path is left (steps 112-130)
    assert violated["policies/cacc_three"] == {"path": [False, True, True], "collision": [True, False, False],
                                               "moving": [False, True, False]}
    assert violated["policies/cacc"] == {"path": [False] * 3, "collision": [True, False, False],
                                         "moving": [False] * 3}
