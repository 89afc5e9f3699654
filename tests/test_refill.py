"""Refilled collection: a finished copy starts its next episode at once, and every episode
still comes back whole, exactly as a lock-step rollout of the same starts gives it."""

import dataclasses

import numpy as np
import pytest
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, load_policy, new_networks
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.rollout import MixedStarts, NominalStarts, ParamStarts, SnapshotStarts, collect_episodes, gae


def same_starts_in_lockstep(cfg, policy, critic, specs, ep, n_workers=None):
    """The episodes of ``ep`` rolled out again, all at once, in lock-step."""
    extra = {} if n_workers is None else {"n_workers": n_workers}
    env = env_from(cfg, len(ep.lengths), **extra)
    return collect_episodes(env, policy, ParamStarts(ep.params, ep.seeds, order="cycle"), np.random.default_rng(9),
                            deterministic=True, critic=critic, specs=specs)


def assert_same_episodes(ep, ref, specs):
    T = ep.actions.shape[1]
    assert ref.actions.shape[1] == T and np.array_equal(ep.lengths, ref.lengths)
    alive = np.arange(T)[None, :] < ep.lengths[:, None]
    assert np.array_equal(ep.actions[alive], ref.actions[alive])
    assert np.array_equal(ep.env_rewards, ref.env_rewards) and np.array_equal(ep.active, ref.active)
    assert np.array_equal(ep.success, ref.success) and np.array_equal(ep.truncated, ref.truncated)
    for b, n in enumerate(ep.lengths):  # every visited state, s_0 (the refill's reset) to s_T
        assert np.array_equal(ep.obs[b, : n + 1], ref.obs[b, : n + 1]), b
        assert np.array_equal(ep.states[b, : n + 1], ref.states[b, : n + 1]), b
        assert (ep.obs[b, n + 1:] == ep.obs[b, n]).all()  # after the end: the last state, frozen
    for s in specs:  # the spec sees each episode's own trace, nothing of the next one
        for f in (s.robustness, s.step_robustness, s.conjunct_robustness):
            assert np.array_equal(f(ep.signals, ep.lengths + 1), f(ref.signals, ref.lengths + 1)), s.name
        assert np.array_equal(ep.robustness[s.name], ref.robustness[s.name])
    a1, r1 = gae(ep, 0.99, 0.95)
    a2, r2 = gae(ref, 0.99, 0.95)
    assert np.array_equal(a1, a2) and np.array_equal(r1, r2)


def test_grid_refill_gives_whole_episodes_equal_to_lockstep():
    policy, critic, cfg, _ = load_policy("policies/gridworld")
    specs = specs_from(cfg)
    env = env_from(cfg, 8)
    ep = collect_episodes(env, policy, NominalStarts(), np.random.default_rng(0), deterministic=True, critic=critic,
                          specs=specs, refill_steps=env.horizon)
    assert len(ep.lengths) > env.num_envs  # copies were refilled
    assert ep.num_steps >= env.num_envs * env.horizon  # no copy stopped before it stepped horizon times
    assert_same_episodes(ep, same_starts_in_lockstep(cfg, policy, critic, specs, ep), specs)


@pytest.mark.parametrize("starts", ["params", "mixed"])
def test_refill_draws_from_the_same_provider(starts):
    policy, critic, cfg, _ = load_policy("policies/gridworld")
    env = env_from(cfg, 4)
    rows = np.array([[5, 0, 5, 1], [4, 0, 5, 0]], float)
    provider = ParamStarts(rows, np.array([3, 4])) if starts == "params" else MixedStarts(rows, np.array([3, 4]), 1.0)
    ep = collect_episodes(env, policy, provider, np.random.default_rng(0), deterministic=True, critic=critic,
                          refill_steps=env.horizon)
    assert len(ep.lengths) > 4 and {tuple(p) for p in ep.params} <= {tuple(r) for r in rows}
    assert_same_episodes(ep, same_starts_in_lockstep(cfg, policy, critic, [], ep), [])


def test_multiwalker_refill_is_whole_and_the_same_for_any_n_workers():
    cfg = load_config("configs/multiwalker.toml")
    specs = specs_from(cfg)
    policy, critic = new_networks(architecture_for(env_from(cfg, 1, n_workers=1), cfg), 0)  # falls quickly
    runs = {}
    for n_workers in (1, 2):
        env = env_from(cfg, 4, n_workers=n_workers)
        runs[n_workers] = collect_episodes(env, policy, NominalStarts(), np.random.default_rng(0),
                                           torch.Generator().manual_seed(0), critic=critic, specs=specs,
                                           refill_steps=150)
        env.close()
    a, b = runs[1], runs[2]
    assert len(a.lengths) > 4 and np.array_equal(a.lengths, b.lengths)
    assert np.array_equal(a.obs, b.obs) and np.array_equal(a.actions, b.actions)
    det = collect_episodes(env_from(cfg, 4, n_workers=2), policy, NominalStarts(), np.random.default_rng(1),
                           deterministic=True, critic=critic, specs=specs, refill_steps=150)
    assert_same_episodes(det, same_starts_in_lockstep(cfg, policy, critic, specs, det, n_workers=1), specs)


def test_refill_needs_a_provider_that_can_draw():
    policy, critic, cfg, _ = load_policy("policies/gridworld")
    env = env_from(cfg, 2)
    snap = env.snapshot()
    with pytest.raises(ValueError, match="refill_steps needs a start provider with draw"):
        collect_episodes(env, policy, SnapshotStarts(snap, np.zeros((2, 4)), np.zeros(2)), np.random.default_rng(0),
                         refill_steps=10)


def test_the_trainer_with_refill_steps_every_copy_the_horizon():
    cfg = load_config("configs/gridworld.toml")
    train = dataclasses.replace(cfg.train, num_envs=8, iterations=1, refill=True)
    env = env_from(cfg, 8)
    policy, critic = new_networks(architecture_for(env, cfg), 0)
    trainer = MAPPOTrainer(env, policy, critic, train, NominalStarts())
    row = trainer.iteration(1)
    assert trainer.env_steps >= 8 * env.horizon and row["episodes"] > 8


def test_a_cut_collection_is_the_refilled_one_stopped_at_the_budget():
    """With ``cut`` every copy steps exactly the budget: each episode is the refilled collection's
    own, whole where it ended before the budget and its prefix (truncated, so bootstrapped) where not."""
    cfg = load_config("configs/cacc.toml")
    specs = specs_from(cfg)
    env = env_from(cfg, 8, horizon=200)
    policy, critic = new_networks(architecture_for(env, cfg), 0)  # crashes after tens of steps, unevenly
    budget = 100

    def collect(cut):
        return collect_episodes(env, policy, NominalStarts(), np.random.default_rng(3), torch.Generator().manual_seed(3),
                                critic=critic, specs=specs, refill_steps=budget, cut=cut)

    whole, cut = collect(False), collect(True)
    assert cut.num_steps == 8 * budget < whole.num_steps  # no copy waited for the longest episode
    assert whole.cut is None and cut.cut is not None and 0 < cut.cut.sum() < len(cut.lengths)
    assert np.array_equal(cut.params, whole.params) and np.array_equal(cut.seeds, whole.seeds)
    assert np.array_equal(cut.whole, ~cut.cut) and whole.whole.all()
    for b, n in enumerate(cut.lengths):
        if cut.cut[b]:
            assert n < whole.lengths[b] and cut.truncated[b] and not cut.success[b]
        else:
            assert n == whole.lengths[b] and cut.truncated[b] == whole.truncated[b]
        assert np.array_equal(cut.actions[b, :n], whole.actions[b, :n])
        assert np.array_equal(cut.obs[b, : n + 1], whole.obs[b, : n + 1])
        assert np.array_equal(cut.env_rewards[b, :n], whole.env_rewards[b, :n])
    _, returns = gae(cut, 0.99, 1.0)
    b = int(np.flatnonzero(cut.cut)[0])
    n = cut.lengths[b]
    live = cut.active[b, n - 1]  # at the cut, the return bootstraps from the critic's value of s_n
    expected = cut.rewards[b, n - 1] + 0.99 * cut.values[b, n]
    assert np.allclose(returns[b, n - 1][live], expected[live], rtol=1e-6)


def test_the_trainer_with_cut_steps_every_copy_exactly_the_horizon_and_counts_whole_episodes():
    cfg = load_config("configs/cacc.toml")
    env = env_from(cfg, 4, horizon=150)
    policy, critic = new_networks(architecture_for(env, cfg), 0)
    train = dataclasses.replace(cfg.train, num_envs=4, iterations=2, refill=True, cut=True)
    trainer = MAPPOTrainer(env, policy, critic, train, NominalStarts())
    collected, collect = [], trainer.collect
    trainer.collect = lambda: collected.append(collect()) or collected[-1]
    rows = [trainer.iteration(k) for k in (1, 2)]
    assert trainer.env_steps == 2 * 4 * 150
    for row, (ep,) in zip(rows, collected):
        assert ep.cut.any() and row["episodes"] == (~ep.cut).sum() >= 4  # each copy's first episode is whole
        assert row["mean_return"] == pytest.approx(ep.returns()[~ep.cut].mean())
        assert row["episode_length"] == pytest.approx(ep.lengths[~ep.cut].mean())
    with pytest.raises(ValueError, match="cut = true needs refill = true"):
        dataclasses.replace(cfg.train, refill=False, cut=True)
    with pytest.raises(ValueError, match="cut needs refill_steps > 0"):
        collect_episodes(env, policy, NominalStarts(), np.random.default_rng(0), cut=True)
