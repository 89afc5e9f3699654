"""Grid world (paper Example 4.1): dynamics, signals, exact solver, PettingZoo API."""

import numpy as np
import pytest

from marlrefine.envs import EnvError, make_env
from marlrefine.envs.gridworld import DEFAULT_LAYOUT, NOOP, RIGHT, UP, GridWorld, as_parallel_env, solve_gridworld
from marlrefine.specs import Spec

SPECS = [Spec("flame", "local", "always(reward[i] + 2 >= 0)"), Spec("collision", "mutual", "always(dist[i,j] > 0)")]


def run(env, start, actions):
    env.reset(params=np.array([start]))
    sig = [env.signals()]
    rewards = []
    for a in actions:
        _, r, done, info = env.step(np.array([a]))
        sig.append(env.signals())
        rewards.append(r[0])
    return {k: np.stack([s[k] for s in sig], 1) for k in sig[0]}, np.array(rewards), done, info


def test_trajectory_1_violates_flame_then_collides():
    # Paper Trajectory 1: A1 (1,0) r r r u r; A2 (2,1) r r u u r
    env = GridWorld(1)
    moves = [(RIGHT, RIGHT), (RIGHT, RIGHT), (RIGHT, UP), (UP, UP), (RIGHT, RIGHT)]
    sig, rewards, done, info = run(env, [1, 0, 2, 1], moves)
    assert rewards[0].tolist() == [-1.0, -3.0]  # A2 enters the flame
    assert rewards[-1].tolist() == [10.0, 10.0] and done[0] and info["success"][0]
    assert SPECS[0].first_violation(sig)[0] == 1
    assert SPECS[1].first_violation(sig)[0] == 3  # both at (1,3)
    sol = solve_gridworld(SPECS)
    assert sol.of([1, 0, 2, 1]) == "type1"  # a safe path to the goal exists


def test_trajectory_2_is_type2_and_start_on_flame_irrecoverable():
    sol = solve_gridworld(SPECS)
    assert sol.of([4, 0, 5, 0]) == "type2"
    assert sol.of([2, 2, 0, 0]) == "irrecoverable" and sol.of([0, 0, 2, 2]) == "irrecoverable"
    assert sol.of([1, 1, 1, 1]) == "irrecoverable"  # a shared start cell collides at t = 0
    # rows 4-5 have no goal path that avoids the flame
    for (r0, _c0, r1, _c1), lab in zip(sol.params.astype(int), sol.label, strict=True):
        if lab != "irrecoverable" and (r0 >= 4 or r1 >= 4):
            assert lab == "type2"
    counts = sol.counts()
    assert sum(counts.values()) == 25 * 25 and counts["doomed"] == 0


def test_solver_agrees_with_brute_force_search():
    """Exhaustive search over all 9^k joint action sequences on a small horizon."""
    horizon = 4
    sol = solve_gridworld(SPECS, horizon=horizon)
    rng = np.random.default_rng(0)
    picks = rng.choice(len(sol.params), 12, replace=False)
    seqs = np.array(np.meshgrid(*[np.arange(9)] * horizon, indexing="ij")).reshape(horizon, -1).T  # (9^h, h)
    env = GridWorld(len(seqs), horizon=horizon)
    for k in picks:
        start = sol.params[k]
        env.reset(params=np.repeat(start[None], len(seqs), 0))
        sig = [env.signals()]
        for t in range(horizon):
            _, _, _, info = env.step(np.stack([seqs[:, t] // 3, seqs[:, t] % 3], 1))
            sig.append(env.signals())
        s = {n: np.stack([x[n] for x in sig], 1) for n in sig[0]}
        safe = SPECS[0].satisfied(s) & SPECS[1].satisfied(s)
        goal = info["success"]
        want = "irrecoverable" if not (SPECS[0].satisfied({n: v[:, :1] for n, v in s.items()})[0]
                                       and SPECS[1].satisfied({n: v[:, :1] for n, v in s.items()})[0]) else \
            ("type1" if (safe & goal).any() else ("type2" if safe.any() else "doomed"))
        assert sol.label[k] == want, start
        assert sol.goal_reachable[k] == goal.any()


def test_rules_blocked_moves_noop_and_done_agents():
    env = GridWorld(1)
    _, r, _, _ = run(env, [3, 2, 5, 4], [(RIGHT, RIGHT)])  # (3,3) obstacle, col 5 outside
    assert r[0].tolist() == [-2.0, -2.0]
    _, r, _, _ = run(env, [0, 3, 5, 0], [(RIGHT, NOOP), (NOOP, UP)])
    assert r.tolist() == [[10.0, -2.0], [0.0, -1.0]]  # a done agent earns nothing
    sig = env.signals()
    assert sig["dist"][0, 0, 1] == env.layout.rows + env.layout.cols  # done: not counted


def test_vectorised_equals_one_by_one_and_snapshot_restore_exact():
    rng = np.random.default_rng(1)
    B = 16
    vec = GridWorld(B)
    params = vec.param_space.sample(B, rng)
    vec.reset(params=params)
    acts = rng.integers(0, 3, size=(10, B, 2))
    singles = [GridWorld(1) for _ in range(B)]
    for b, e in enumerate(singles):
        e.reset(params=params[b:b + 1])
    for t in range(4):
        vec.step(acts[t])
    snap = vec.snapshot()
    tail = [vec.step(acts[t]) for t in range(4, 10)]
    vec.restore(snap)
    again = [vec.step(acts[t]) for t in range(4, 10)]
    for (o1, r1, d1, _), (o2, r2, d2, _) in zip(tail, again, strict=True):
        assert np.array_equal(o1, o2) and np.array_equal(r1, r2) and np.array_equal(d1, d2)
    for b, e in enumerate(singles):
        for t in range(10):
            o, r, d, _ = e.step(acts[t, b:b + 1])
        assert np.array_equal(o[0], tail[-1][0][b]) and np.array_equal(r[0], tail[-1][1][b])


def test_layout_is_data_and_params_validated():
    env = make_env("gridworld", 2, layout=["..G", "F#."], horizon=5)
    assert env.param_space.valid(np.array([[1, 0, 1, 2], [1, 1, 0, 0], [0, 2, 1, 0]])).tolist() == [True, False, False]
    assert len(env.param_space.enumerate()) == 16  # 4 valid cells, ordered pairs
    with pytest.raises(EnvError, match="invalid initial parameters"):
        env.reset(params=np.array([[1, 1, 0, 0], [0, 0, 0, 1]]))
    with pytest.raises(EnvError, match="unknown cell character 'X'"):
        GridWorld(1, layout=["..X"])
    with pytest.raises(EnvError, match=r"actions must have shape \(2, 2\)"):
        env.reset(seed=0)
        env.step(np.zeros((2, 3), dtype=int))
    with pytest.raises(EnvError, match="unknown env 'nope'"):
        make_env("nope")


def test_parallel_env_passes_pettingzoo_api_test(strict_api_test):
    strict_api_test(as_parallel_env(), num_cycles=100)
    env = as_parallel_env(layout=DEFAULT_LAYOUT)
    obs, _ = env.reset(seed=3, options={"params": [4, 0, 5, 0]})
    assert set(obs) == {"agent_0", "agent_1"}


def test_strict_api_test_fails_on_pettingzoo_warnings(strict_api_test):
    """The fixture used for our envs' API tests turns PettingZoo's warnings into failures."""
    import numpy as np
    from gymnasium import spaces
    from pettingzoo import ParallelEnv

    obs_space, act_space = spaces.Box(-1, 1, (2,), np.float32), spaces.Discrete(2)

    class ForgetsAnInfo(ParallelEnv):
        metadata = {"name": "forgets_v0"}
        possible_agents = ["a", "b"]

        def observation_space(self, agent):
            return obs_space

        def action_space(self, agent):
            return act_space

        def reset(self, seed=None, options=None):
            self.agents, self.t = list(self.possible_agents), 0
            return {a: np.full(2, 0.5, np.float32) for a in self.agents}, {a: {} for a in self.agents}

        def step(self, actions):
            self.t += 1
            done = self.t >= 5
            out = ({a: np.full(2, 0.5, np.float32) for a in self.agents}, {a: 0.0 for a in self.agents},
                   {a: done for a in self.agents}, {a: False for a in self.agents}, {"a": {}})  # no info for "b"
            self.agents = [] if done else self.agents
            return out

    with pytest.raises(UserWarning, match="Live agent was not given"):
        strict_api_test(ForgetsAnInfo(), num_cycles=10)
