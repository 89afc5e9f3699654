"""Refinement: β (Prop. 4.6), rewards and attribution, saddle states, classification, the loop."""

import json
import tomllib

import numpy as np
import pytest

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config, parse_config
from marlrefine.envs.gridworld import DEFAULT_LAYOUT, GridWorld, solve_gridworld
from marlrefine.refine.classify import Replay, classify, corrected_by
from marlrefine.refine.shaping import ShapingConfig, importance_factor, type1_reward, type2_reward
from marlrefine.refine.type2 import find_saddle_states
from marlrefine.rl.rollout import Episodes, ParamStarts, SnapshotStarts, collect_episodes
from marlrefine.specs import Spec

SPECS = [Spec("flame", "local", "always(reward[i] + 2 >= 0)"), Spec("collision", "mutual", "always(dist[i,j] > 0)")]


def test_importance_factor_satisfies_prop_4_6_and_is_finite():
    rng = np.random.default_rng(0)
    r = rng.uniform(-10, 10, 10000)
    phi = -rng.exponential(1.0, 10000)
    t = rng.integers(1, 500, 10000)
    beta = importance_factor(r, phi, t, safety_factor=2.0, floor=1e-3, cap=1e9)
    assert np.isfinite(beta).all()
    bound = r / -(phi - t)
    assert (beta > bound).all()  # Prop. 4.6: β_t > r_t / -(φ_X(s') - t)
    assert (r + beta * (phi - t) < 0).all()  # hence the shaped reward of a violating step is negative
    # r = 0 and φ -> 0: finite, the floor
    assert importance_factor(0.0, -1e-300, 1) == pytest.approx(1.0)
    assert importance_factor(0.0, 0.0, 1) == 1.0
    assert np.isfinite(importance_factor(1e6, 0.0, 1, cap=100.0)) and importance_factor(1e6, 0.0, 1, cap=100.0) == 100.0


def fake_episode(rewards, satisfied, robustness):
    """Episodes with only what the shaping reads: env rewards (B,T,M), satisfied/robustness (B,T+1,M)."""
    B, T, M = rewards.shape
    return Episodes(obs=None, features=None, states=None, actions=None, log_probs=None, env_rewards=rewards,
                    rewards=rewards, active=np.ones((B, T + 1, M), bool), lengths=np.full(B, T),
                    success=np.zeros(B, bool), truncated=np.zeros(B, bool), signals={}, params=None, seeds=None,
                    robustness=robustness, satisfied=satisfied)


def test_rewards_attribute_penalties_per_agent():
    # 3 agents, 2 steps; at s_1 agent 0 violates the local spec; at s_2 the pair (1,2) collides
    r = np.full((1, 2, 3), -1.0)
    sat_local = np.ones((1, 3, 3), bool)
    sat_local[0, 1, 0] = False
    rob_local = np.ones((1, 3, 3))
    rob_local[0, 1, 0] = -2.0
    sat_mut = np.ones((1, 3, 3), bool)
    sat_mut[0, 2, 1:] = False  # mutual: both agents of the pair
    rob_mut = np.ones((1, 3, 3))
    rob_mut[0, 2, 1:] = 0.0
    sat_glob = np.ones((1, 3, 3), bool)
    rob_glob = np.ones((1, 3, 3))
    ep = fake_episode(r, {"l": sat_local, "m": sat_mut, "g": sat_glob}, {"l": rob_local, "m": rob_mut, "g": rob_glob})
    cfg = ShapingConfig(safety_factor=2.0, beta_floor=1.0, time_weight=1.0)
    shaped = type1_reward(cfg)(ep)
    assert shaped[0, 0].tolist() == [-1 + 1.0 * (-2.0 - 1), -1, -1]  # only agent 0, at t' = 1
    assert shaped[0, 1].tolist() == [-1, -1 + 1.0 * (0.0 - 2), -1 + 1.0 * (0.0 - 2)]  # both of the pair
    t2 = type2_reward(ShapingConfig(delta=0.5, beta_floor=1.0, time_weight=0.0))(ep)
    assert t2[0, 0].tolist() == [-3.0, 0.5, 0.5] and t2[0, 1].tolist() == [0.5, -1.0, -1.0]
    # global: every agent
    sat_glob[0, 1, :] = False
    rob_glob[0, 1, :] = -1.0
    shaped = type1_reward(ShapingConfig(beta_floor=1.0, time_weight=0.0))(ep)
    assert (shaped[0, 0, 1:] == -1 + (-1.0 - 1)).all()
    assert type1_reward(cfg, use_beta=False)(ep)[0, 0, 0] == -1 + (-2.0 - 1.0 - 1)  # Policy A: β = 1, φ_X summed


class Scripted:
    """A 'policy' that plays fixed joint actions (for saddle-state tests): an ActingPolicy, no network."""

    n_agents, action_kind = 2, "discrete"

    def __init__(self, plan):
        self.plan, self.t = plan, 0

    def features(self, obs):
        return np.asarray(obs, np.float32)

    def act(self, obs, deterministic=True, generator=None, epsilon=0.0):
        a = np.array(self.plan[min(self.t, len(self.plan) - 1)])
        self.t += 1
        return np.broadcast_to(a, obs.shape[:2]).copy(), np.zeros(obs.shape[:2])


def test_saddle_state_is_the_state_before_the_first_violation():
    # Trajectory 2 of the paper: A1 (4,0), A2 (5,0): right, right, up, up -> A1 enters the flame at t = 4
    plan = [(0, 0), (0, 0), (1, 1), (1, 1), (2, 2)]
    params = np.array([[4, 0, 5, 0], [2, 2, 0, 0], [0, 3, 1, 0]], float)  # cex, irrecoverable, never violates
    plan_noop = [(2, 2)] * 10
    sad = find_saddle_states(lambda n: GridWorld(n), Scripted(plan), SPECS, params[:1], np.zeros(1))
    assert sad.rows.tolist() == [0] and sad.times.tolist() == [3]
    assert sad.snapshot["pos"][0].tolist() == [[3, 2], [4, 2]] and sad.snapshot["t"][0] == 3
    none = find_saddle_states(lambda n: GridWorld(n), Scripted(plan_noop), SPECS, params[1:], np.zeros(2))
    assert len(none) == 0  # irrecoverable (violated at s_0) and safe ones have no saddle
    env = GridWorld(4)
    obs = sad.starts()(env, np.random.default_rng(0))[0]
    assert obs.shape == (4, 2, env.observation_space.shape[0]) and (env.snapshot()["pos"] == [[3, 2], [4, 2]]).all()


def test_classification_and_corrected_by():
    def rp(violated, first, success):
        return Replay(np.array(violated), np.array(first), np.array(success), np.zeros(len(violated)))

    initial = rp([True] * 4, [0, 3, 2, 5], [False] * 4)
    after1 = rp([True, False, True, True], [0, -1, 2, 5], [False, True, False, False])
    after2 = rp([True, False, False, True], [0, -1, -1, 4], [False, True, False, False])
    assert classify(initial, after2).tolist() == ["irrecoverable", "type1", "type2", "uncorrected"]
    assert corrected_by(after1, after2) == [None, "type1", "type2", None]


def small_config(tmp_path, **refine):
    data = tomllib.loads(open("configs/gridworld.toml").read())
    data["run"]["policy"] = "policies/gridworld"
    data["falsify"].update(budget=64, batch=16)
    data["refine"].update(baselines=False, retest=False, distance_episodes=100, **refine)
    data["loop"] = {"max_rounds": 1}
    return parse_config(data, str(tmp_path / "c.toml"))


@pytest.mark.slow  # the grid config's full refinement settings (93 s); tests/test_loop.py runs small loops
def test_grid_loop_end_to_end_seeded(tmp_path):
    """A shortened `marlrefine run` (64 BO evaluations per spec, no baselines/retest): every
    counterexample classified in agreement with the exact solver, none recoverable left."""
    from marlrefine.pipeline import run_pipeline
    from marlrefine.records import read_classified

    cfg = small_config(tmp_path)
    metrics = run_pipeline(cfg, tmp_path / "run", progress=False)
    cex = [c.to_json() for c in read_classified(tmp_path / "run")]
    sol = solve_gridworld(specs_from(cfg))
    names = env_from(cfg, 1).param_space.names
    truth = [sol.of([c["params"][n] for n in names]) for c in cex]
    assert [c["class"] for c in cex] == truth
    for name, s in metrics["first_pass"]["specs"].items():
        assert s["after_type2"] == s["irrecoverable"], name
    assert {c["corrected_by"] for c in cex if c["class"] == "type1"} <= {"type1", "type2"}
    irrecoverable = [c for c in cex if c["class"] == "irrecoverable"]
    assert irrecoverable and all(c["corrected_by"] is None for c in irrecoverable)
    assert (tmp_path / "run" / "report.md").exists() and metrics["first_pass"]["distance"]["n"] == 100 + len(cex)
    # a re-run continues from the saved phases and reproduces the metrics
    again = run_pipeline(cfg, tmp_path / "run", progress=False)
    assert again["first_pass"] == metrics["first_pass"]


@pytest.mark.slow
@pytest.mark.parametrize("config", ["configs/gridworld.toml", "configs/gridworld_b.toml"])
def test_grid_loop_final_policy_violates_no_start_that_has_a_safe_plan(tmp_path, config):
    """`marlrefine run CONFIG` with its loop (13 and 23 minutes here with the other core busy), then π_final from all
    valid starts against the exact solver: no start with a violation-free plan (type1 or type2)
    is violated, and the goal is reached from at least 98 % of the type1 starts."""
    from marlrefine.config import load_config
    from marlrefine.experiment import evaluate_policy
    from marlrefine.pipeline import run_pipeline
    from marlrefine.rl.checkpoint import load_checkpoint

    cfg = load_config(config)
    metrics = run_pipeline(cfg, tmp_path / "run", progress=False)
    assert metrics["loop"]["clean"]
    sol = solve_gridworld(specs_from(cfg), cfg.env.options.get("layout", DEFAULT_LAYOUT))
    final, _, _ = load_checkpoint(tmp_path / "run" / "policies" / "final")
    ev = evaluate_policy(cfg, final, params=env_from(cfg, 1).param_space.enumerate())
    violated = np.any([s.violated for s in ev.specs.values()], axis=0)
    assert not (violated & np.isin(sol.label, ["type1", "type2"])).any()
    assert ev.success[sol.label == "type1"].mean() >= 0.98


def test_loop_with_no_counterexample_completes(tmp_path):
    """A spec the policy never violates: every phase runs on an empty set and reports zeros."""
    from marlrefine.pipeline import run_pipeline

    data = tomllib.loads(open("configs/gridworld.toml").read())
    data["specs"] = [{"name": "inside", "scope": "local", "formula": "always(row[i] >= 0)"}]
    data["falsify"].update(budget=16, batch=8)
    data["refine"].update(distance_episodes=50)
    data["loop"] = {"max_rounds": 1}
    m = run_pipeline(parse_config(data, "c.toml"), tmp_path / "run", progress=False)
    assert m["first_pass"]["specs"]["inside"]["found"] == 0 and m["first_pass"]["specs"]["inside"]["retest_found"] == 0
    assert m["first_pass"]["distance"] == {"mean": 0.0, "std": 0.0, "n": 50,  # π_safe is π_old
                             "normalised": {"mean": 0.0, "std": 0.0, "n": 50}}
    assert json.loads((tmp_path / "run" / "counterexamples.json").read_text()) == []


def test_sub_policy_stops_once_converged_and_trains_on_otherwise():
    import torch

    from marlrefine.experiment import architecture_for, new_networks
    from marlrefine.refine.type1 import train_sub_policy
    from marlrefine.rl.mappo import TrainConfig

    env = GridWorld(8)
    params = np.array([[5, 0, 5, 1]], float)
    calls = []

    def converged_at_second_check(policy):  # the rows still failing: none at the second check
        calls.append(len(calls))
        return np.array([], int) if len(calls) == 2 else np.array([0])

    torch.manual_seed(0)
    sub, critic = new_networks(architecture_for(env, load_config("configs/gridworld.toml")), 0)
    cfg = TrainConfig(iterations=20, num_envs=8, checkpoint_every=3)
    tr = train_sub_policy(env, sub, critic, specs=SPECS, params=params, seeds=np.zeros(1), train=cfg,
                          shaping=ShapingConfig(), progress=False, converged=converged_at_second_check)
    assert len(tr.history) == 6 and len(calls) == 2
    tr = train_sub_policy(env, sub, critic, specs=SPECS, params=params, seeds=np.zeros(1), train=cfg,
                          shaping=ShapingConfig(), progress=False)
    assert len(tr.history) == 20


def test_sub_std_widens_pi_subs_exploration_only_while_it_trains():
    """[refine] sub_std: π_sub trains with an action std of at least that fraction of each
    action's range (a higher own std is kept), and ends with the std it started with."""
    import torch

    from marlrefine.experiment import architecture_for, new_networks
    from marlrefine.refine.type1 import train_sub_policy, widen_exploration
    from marlrefine.rl.mappo import TrainConfig

    cfg = load_config("configs/cacc.toml")
    env = env_from(cfg, 4)
    sub, critic = new_networks(architecture_for(env, cfg), 0)
    with torch.no_grad():
        sub.log_std.copy_(torch.log(torch.tensor([0.05, 0.5])))  # acceleration (range 5), steering (0.8)
    own = sub.log_std.detach().clone()
    seen = []

    def record_std(policy):
        seen.append(policy.log_std.exp().detach().clone())
        return np.array([], int)

    train_sub_policy(env, sub, critic, specs=specs_from(cfg), params=env.param_space.sample(2, np.random.default_rng(0)),
                     seeds=np.zeros(2), train=TrainConfig(iterations=2, num_envs=4, checkpoint_every=1),
                     shaping=ShapingConfig(), progress=False, converged=record_std, std_floor=0.1)
    assert len(seen) == 1
    assert seen[0][0] == pytest.approx(0.5, rel=0.05) and seen[0][1] == pytest.approx(0.5, rel=0.05)
    assert torch.equal(sub.log_std, own)  # its own std back for Alg. 2
    assert widen_exploration(sub, 0.0) is None and torch.equal(sub.log_std, own)
    grid = GridWorld(2)
    discrete = new_networks(architecture_for(grid, load_config("configs/gridworld.toml")), 0)[0]
    assert widen_exploration(discrete, 0.1) is None
    with pytest.raises(ValueError, match=r"refine.sub_std must be in \[0, 1\]"):
        parse_config({**cfg.to_dict(), "refine": {**cfg.to_dict()["refine"], "sub_std": 2.0}}, "t.toml")


def test_focused_starts_give_half_of_the_draws_to_the_focus_rows():
    from marlrefine.rl.rollout import ParamStarts

    env = GridWorld(8)
    starts = ParamStarts(np.array([[5, 0, 5, 1], [4, 0, 5, 1], [3, 0, 5, 1], [2, 0, 5, 1]], float), order="random")
    rng = np.random.default_rng(0)
    uniform = np.concatenate([starts.draw(env, rng, 1000)[0][:, 0] for _ in range(4)])
    starts.focus = np.array([3])
    focused = np.concatenate([starts.draw(env, rng, 1000)[0][:, 0] for _ in range(4)])
    assert abs((uniform == 2).mean() - 0.25) < 0.03
    assert abs((focused == 2).mean() - (0.5 + 0.5 * 0.25)) < 0.03  # half from row 3, the rest uniform
    assert set(focused) == {2.0, 3.0, 4.0, 5.0}  # the other rows are still drawn


def test_ratio_update_stops_once_converged_and_runs_every_round_otherwise():
    """Alg. 2 with ``converged``: the update ends after the first round whose policy passes the
    check (the smallest change that fixes the counterexamples); without it, all rounds run."""
    from marlrefine.experiment import architecture_for, new_networks
    from marlrefine.refine.type1 import PolicyUpdate, update_policy
    from marlrefine.rl.ppo import PPOConfig

    env = GridWorld(8)
    params = np.array([[5, 0, 5, 1], [4, 0, 5, 1]], float)
    old, old_critic = new_networks(architecture_for(env, load_config("configs/gridworld.toml")), 0)
    sub, sub_critic = new_networks(architecture_for(env, load_config("configs/gridworld.toml")), 1)
    settings = PolicyUpdate(ppo=PPOConfig(epochs=1), shaping=ShapingConfig(), rounds=5, rollouts=1, gamma=0.99,
                            lam=0.95, seed=0)
    calls = []

    def converged_at_second_round(policy):
        calls.append(policy)
        return len(calls) == 2

    run = dict(specs=SPECS, params=params, seeds=np.zeros(2, np.int64), settings=settings)
    early, _, stats = update_policy(env, old, old_critic, sub, sub_critic, **run, converged=converged_at_second_round)
    assert stats.rounds == 2 and len(calls) == 2 and calls[-1] is early
    full, _, all_stats = update_policy(env, old, old_critic, sub, sub_critic, **run)
    assert all_stats.rounds == 5 and all_stats.env_steps > stats.env_steps > 0


def test_episode_beta_keeps_the_margin_and_satisfies_prop_4_6():
    """β = "episode": at fixed r and t the shaped reward strictly decreases as the violation
    deepens (the "step" form's β (φ - t) = -safety · r cancels the margin), and Prop. 4.6's bound
    β > r / -(φ - t) holds at every violated step."""
    phis = np.array([-0.01, -0.5, -3.0])
    T = 4
    r = np.full((3, T, 1), 2.7)
    violated = np.zeros((3, T + 1, 1), bool)
    violated[:, 2] = True  # s_2 violated in every episode, φ = phis
    rob = np.ones((3, T + 1, 1))
    rob[:, 2, 0] = phis
    ep = fake_episode(r, {"s": ~violated}, {"s": rob})
    for time_weight in (0.0, 1.0):
        shaped = type1_reward(ShapingConfig(beta="episode", time_weight=time_weight))(ep)[:, 1, 0]
        assert (np.diff(shaped) < 0).all(), shaped  # deeper violation, lower reward
        t2 = type2_reward(ShapingConfig(beta="episode", time_weight=time_weight))(ep)[:, 1, 0]
        assert (np.diff(t2) < 0).all(), t2
    step = type1_reward(ShapingConfig(beta="step"))(ep)[:, 1, 0]
    assert np.allclose(step, 2.7 - 2 * 2.7)  # the margin cancels: -5.4 + 2.7 for every φ
    rng = np.random.default_rng(0)
    rew = rng.uniform(-10, 10, (50, 30, 2))
    bad = rng.random((50, 30, 2)) < 0.3
    phi = np.where(bad, -rng.exponential(1.0, bad.shape), 0.0)
    t = np.arange(1, 31, dtype=float)[None, :, None]
    from marlrefine.refine.shaping import episode_importance
    beta = np.broadcast_to(episode_importance(rew, bad, t), rew.shape)
    assert (beta[bad] > (rew / -(phi - t))[bad]).all()
    with pytest.raises(ValueError, match="beta must be"):
        ShapingConfig(beta="margin")


def test_type2_pays_a_safe_finish_for_the_steps_it_leaves_where_the_env_keeps_its_clock():
    """Type-2's δ per safe step would make stopping short of the goal pay more than reaching it;
    an agent that finishes safely is paid δ for each step left before the horizon."""
    # 2 agents, 4 steps, episode 0 from a start with 6 steps left: agent 0 finishes at step 1 (acts
    # at t = 0, 1), agent 1 at step 3, when the episode ends in success before the horizon
    r = np.zeros((2, 4, 2))
    sat = {"s": np.ones((2, 5, 2), bool)}
    rob = {"s": np.ones((2, 5, 2))}
    ep = fake_episode(r, sat, rob)
    ep.active[0, 2:, 0] = False
    ep.active[0, 4:, 1] = False
    ep.success[0] = True
    # episode 1: ended by the horizon (4 steps left at its start): nobody finishes early
    ep.truncated[1] = True
    ep.active[1, 4:, :] = False
    cfg = ShapingConfig(delta=0.5, beta_floor=1.0, time_weight=0.0)
    assert (type2_reward(cfg)(ep) == 0.5).all()  # no clock: the paper's reward
    ep.steps_left = np.array([6, 4])
    shaped = type2_reward(cfg)(ep)
    assert shaped[0, :, 0].tolist() == [0.5, 0.5 + 0.5 * (6 - 2), 0.5, 0.5]  # finished after step 1: 4 left
    assert shaped[0, :, 1].tolist() == [0.5, 0.5, 0.5, 0.5 + 0.5 * (6 - 4)]  # the success at step 3: 2 left
    assert (shaped[1] == 0.5).all()  # the horizon ended it: nothing left
    # a finish into a violation earns no bonus (the penalty stands)
    sat["s"][0, 2, 0], rob["s"][0, 2, 0] = False, -1.0
    assert type2_reward(cfg)(ep)[0, 1, 0] == 1.0 * (-1.0 - 1)


def test_a_grid_collection_from_a_snapshot_knows_the_steps_it_has_left():
    env = GridWorld(num_envs=3, horizon=10)
    env.reset(seed=0, params=np.array([[5, 0, 5, 1]] * 3, float))
    env.step(np.full((3, 2), 2))  # three no-action steps: the clock reads 3
    env.step(np.full((3, 2), 2))
    env.step(np.full((3, 2), 2))
    snap = env.snapshot()
    from_snapshot = SnapshotStarts(snap, np.zeros((3, 4)), np.zeros(3, np.int64), order="cycle")
    ep = collect_episodes(env, Scripted([(2, 2)] * 10), from_snapshot, np.random.default_rng(0), deterministic=True)
    assert ep.steps_left.tolist() == [7, 7, 7] and ep.lengths.tolist() == [7, 7, 7]
    fresh = collect_episodes(env, Scripted([(2, 2)] * 10), ParamStarts(np.array([[5, 0, 5, 1]] * 3, float)),
                             np.random.default_rng(0), deterministic=True)
    assert fresh.steps_left.tolist() == [10, 10, 10]
