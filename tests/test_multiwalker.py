"""Multiwalker on the generic PettingZoo adapter: tilt edits, exact replay, the API test, the README example."""

import json
import math
import pathlib
import subprocess
import sys

import numpy as np
import pytest

from marlrefine.builders import specs_from
from marlrefine.config import load_config
from marlrefine.envs import EnvError, make_env
from marlrefine.envs.multiwalker import HULL_LENGTH, Multiwalker, _base, as_parallel_env

ROOT = pathlib.Path(__file__).resolve().parents[1]


def random_actions(n, B, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.uniform(-1, 1, (B, 2, 4)).astype(np.float32) for _ in range(n)]


def test_tilt_rotates_the_whole_walker_and_refreshes_the_observation():
    env = make_env("multiwalker", 2, angle_bound=0.3)
    flat = env.reset(seed=[5, 5], params=np.zeros((2, 6)))
    tilted = env.reset(seed=[5, 5], params=np.array([[0.25, 0.5, -0.2, -0.1, 0, 0]] * 2))
    sig = env.signals()
    np.testing.assert_allclose(sig["hull_angle"][0], [0.25, -0.1], atol=1e-12)
    # the observation starts with the hull angle and the hull velocity (PettingZoo's scaling)
    assert tilted[0, 0, 0] == pytest.approx(0.25) and tilted[0, 1, 0] == pytest.approx(-0.1)
    assert tilted[0, 0, 2] == pytest.approx(0.3 * 0.5 * (600 / 30) / 50, rel=1e-5)
    # legs turned with the hull: joint angles (obs 4, 6, 9, 11) are unchanged
    np.testing.assert_allclose(tilted[0, :, [4, 6, 9, 11]], flat[0, :, [4, 6, 9, 11]], atol=1e-5)
    walker = _base(env.envs[0]).walkers[0]
    for leg in walker.legs:
        assert leg.linearVelocity[0] == pytest.approx(0.5) and leg.linearVelocity[1] == pytest.approx(-0.2)
    # hulls start 10 terrain steps apart: gap = 140/30 - 64/30
    assert sig["gap"][0, 0, 1] == pytest.approx(140 / 30 - HULL_LENGTH, abs=1e-6)
    assert sig["fallen"][0] == 0.0 and sig["package_height"][0] == 0.0


def test_replay_from_a_snapshot_is_exact_and_episodes_are_deterministic():
    p = np.array([[0.2, 0.5, 0, -0.2, 0, 0.5], [0.0] * 6, [-0.3, -1, -1, 0.3, 1, 1]])
    acts = random_actions(120, 3)
    runs = []
    for _ in range(2):
        env = make_env("multiwalker", 3, angle_bound=0.3)
        env.reset(seed=[1, 2, 3], params=p)
        out = []
        for t, a in enumerate(acts):
            out.append(env.step(a)[:3])
            if t == 40:
                snap = {k: np.array(v, copy=True) for k, v in env.snapshot().items()}
        runs.append(out)
    for (o1, r1, d1), (o2, r2, d2) in zip(*runs, strict=True):
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
    other = make_env("multiwalker", 3, angle_bound=0.3)
    other.reset(seed=[7, 7, 7])
    obs = other.restore(snap)
    assert np.array_equal(obs, runs[0][40][0])
    for t in range(41, 120):
        o, r, d, _ = other.step(acts[t])
        assert np.array_equal(o, runs[0][t][0]) and np.array_equal(r, runs[0][t][1])


def test_parallel_env_passes_pettingzoo_api_test(strict_api_test):
    strict_api_test(as_parallel_env(horizon=40), num_cycles=60)


def test_fall_ends_the_episode_and_the_signals_freeze():
    env = make_env("multiwalker", 1, angle_bound=0.3, horizon=300)
    env.reset(seed=0, params=np.array([[0.3, -1, -1, -0.3, 1, -1]]))
    for a in random_actions(300, 1, seed=3):
        _, r, done, info = env.step(a)
        if done[0]:
            break
    assert done[0] and not info["success"][0] and env.signals()["fallen"][0] == 1.0
    frozen = env.signals()
    env.step(np.zeros((1, 2, 4), np.float32))
    assert all(np.array_equal(frozen[k], v) for k, v in env.signals().items())
    assert not env.active().any()


def test_config_specs_parse_and_bad_params_fail_in_one_line():
    cfg = load_config(ROOT / "configs/multiwalker.toml")
    assert {s.name for s in specs_from(cfg)} == {"fall", "collision", "package"}
    env = make_env("multiwalker", 1, angle_bound=0.3)
    with pytest.raises(EnvError, match="hull_angle0"):
        env.reset(params=np.array([[1.0, 0, 0, 0, 0, 0]]))
    with pytest.raises(EnvError, match="angle_bound"):
        make_env("multiwalker", 1, angle_bound=-1.0)
    assert math.isclose(env.param_space.high[0], 0.3)


def test_docs_custom_env_example_runs_and_is_the_one_shown():
    example = (ROOT / "examples/custom_env.py").read_text()
    page = (ROOT / "docs/own-env.md").read_text()
    body = example.split('"""', 2)[2].strip()
    assert body in page, "docs/own-env.md's custom-env example is out of date with examples/custom_env.py"
    out = subprocess.run([sys.executable, str(ROOT / "examples/custom_env.py")], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "obs (4, 2, 2) done [True, True, True, True]" in out.stdout


def test_sharded_copies_give_identical_results_for_any_n_workers():
    p = np.array([[0.2, 0.5, 0, -0.2, 0, 0.5], [0.0] * 6, [-0.3, -1, -1, 0.3, 1, 1]])
    acts = random_actions(80, 3, seed=1)
    runs = []
    for n_workers in (1, 2, 3):
        env = make_env("multiwalker", 3, angle_bound=0.3, n_workers=n_workers)
        out = [env.reset(seed=[1, 2, 3], params=p), env.state()]
        for t, a in enumerate(acts):
            o, r, d, info = env.step(a)
            out += [o, r, d, info["active"], *env.signals().values()]
            if t == 30:
                snap = {k: np.array(v, copy=True) for k, v in env.snapshot().items()}
        out.append(env.state())
        out.append(env.restore(snap))
        out += list(env.signals().values())
        env.close()
        runs.append(out)
    for other in runs[1:]:
        assert len(other) == len(runs[0]) and all(np.array_equal(x, y) for x, y in zip(runs[0], other, strict=True))


def test_replaying_a_stored_counterexample_twice_gives_identical_trajectories():
    import json

    import torch

    from marlrefine.experiment import architecture_for, new_networks
    from marlrefine.rl.rollout import ParamStarts, collect_episodes

    cfg = load_config(ROOT / "configs/multiwalker.toml")
    stored = json.loads(json.dumps({"params": {"hull_angle0": 0.29, "vx0": -0.7, "vy0": 0.4, "hull_angle1": -0.1,
                                               "vx1": 0.9, "vy1": -0.3}, "seed": 123}))
    names = make_env("multiwalker", 1).param_space.names
    params = np.array([[stored["params"][n] for n in names]])
    runs = []
    for n_workers in (1, 2):
        env = make_env("multiwalker", 2, horizon=150, angle_bound=0.3, n_workers=n_workers)
        torch.manual_seed(0)
        policy, _ = new_networks(architecture_for(env, cfg), 0)
        for _ in range(2):
            ep = collect_episodes(env, policy, ParamStarts(np.repeat(params, 2, 0), np.array([stored["seed"]] * 2),
                                                           order="cycle"),
                                  np.random.default_rng(0), None, deterministic=True, specs=specs_from(cfg))
            runs.append(ep)
        env.close()
    first = runs[0]
    for ep in runs[1:]:
        assert np.array_equal(ep.obs, first.obs) and np.array_equal(ep.env_rewards, first.env_rewards)
        assert all(np.array_equal(ep.signals[k], first.signals[k]) for k in first.signals)
        assert np.array_equal(ep.lengths, first.lengths)


def test_evaluate_reports_the_package_distance_under_task(tmp_path):
    from marlrefine.cli import main

    out = tmp_path / "ev.json"
    assert main(["evaluate", "--policy", "policies/multiwalker", "--episodes", "3", "--json", str(out)]) == 0
    task = json.loads(out.read_text())["task"]["package_distance_m"]
    assert task["p10"] <= task["median"] and abs(task["median"]) < 50  # metres carried in 500 steps


def test_the_direct_env_steps_exactly_as_pettingzoos_wrapped_parallel_env():
    import torch
    from pettingzoo.sisl import multiwalker_v9

    from marlrefine.envs.pettingzoo import ParallelEnvVec
    from marlrefine.experiment import architecture_for, new_networks
    from marlrefine.rl.rollout import NominalStarts, collect_episodes

    direct = Multiwalker(6)

    def wrapped():
        return multiwalker_v9.parallel_env(n_walkers=2, position_noise=0.0, angle_noise=0.0, max_cycles=500,
                                           remove_on_fall=False)

    reference = ParallelEnvVec(wrapped, 6, direct.param_space, 500, signals=direct._walker_signals,
                               signal_shapes=direct.signal_shapes, set_params=direct._set_start,
                               success=direct._carried, env_id="multiwalker")
    cfg = load_config("configs/multiwalker.toml")
    policy, critic = new_networks(architecture_for(direct, cfg), 3)  # falls at different times
    eps = [collect_episodes(env, policy, NominalStarts(), np.random.default_rng(5), torch.Generator().manual_seed(5),
                            critic=critic, refill_steps=120) for env in (direct, reference)]
    a, b = eps
    assert len(a.lengths) > 6 and np.array_equal(a.lengths, b.lengths)
    for name in ("obs", "states", "actions", "env_rewards", "active", "success", "truncated"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    for k in a.signals:
        assert np.array_equal(a.signals[k], b.signals[k]), k


def test_the_shipped_policy_walks_much_further_than_the_first_one():
    from marlrefine.experiment import evaluate_policy, load_policy

    cfg = load_config("configs/multiwalker.toml")
    carried, fell = {}, {}
    for name in ("multiwalker", "multiwalker_v0"):
        policy = load_policy(f"policies/{name}")[0]
        ev = evaluate_policy(cfg, policy, episodes=8, seed=0, batch=8)
        carried[name] = float(np.median(ev.task["package_distance_m"]))
        fell[name] = float(np.mean(ev.task["fell"]))
    assert carried["multiwalker"] >= 5.0 and carried["multiwalker"] > 4 * carried["multiwalker_v0"], carried
    assert fell["multiwalker"] <= 0.25, fell  # 8 episodes: at most 2 falls (4.2 % over 528 in docs)


def test_fall_penalties_are_env_options_that_reach_pettingzoo():
    env = make_env("multiwalker", 1, terminate_reward=-400.0, fall_reward=-20.0)
    base = _base(env.envs[0])
    assert base.terminate_reward == -400.0 and base.fall_reward == -20.0
    with pytest.raises(EnvError, match="option 'terminate_reward' must be a finite number"):
        make_env("multiwalker", 1, terminate_reward="big")
