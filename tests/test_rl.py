"""MAPPO pieces: networks, GAE, the shared PPO update, training determinism, checkpoints."""

import dataclasses
import json

import numpy as np
import pytest
import torch
from gymnasium import spaces

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, evaluate_policy, load_policy, new_networks, train_policy
from marlrefine.rl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from marlrefine.rl.mappo import read_log
from marlrefine.rl.networks import ActionSpec, Architecture, Critic, Policy
from marlrefine.rl.ppo import PPOConfig, Samples, make_optimizer, ppo_update
from marlrefine.rl.rollout import Episodes, ParamStarts, collect_episodes, gae


def small_cfg(iterations=3, **train):
    cfg = load_config("configs/gridworld.toml")
    t = dataclasses.replace(cfg.train, iterations=iterations, num_envs=32, checkpoint_every=2, **train)
    return dataclasses.replace(cfg, train=t)


def test_box_policy_log_prob_is_of_the_action_sent_and_in_bounds():
    arch = Architecture(obs_dim=3, state_dim=4, n_agents=2,
                        action=ActionSpec.from_space(spaces.Box(np.array([-1.0, 0.0], np.float32),
                                                                np.array([1.0, 5.0], np.float32))))
    torch.manual_seed(0)
    pol = Policy(arch)
    obs = np.random.default_rng(0).normal(size=(64, 2, 3)).astype(np.float32)
    a, logp = pol.act(obs, generator=torch.Generator().manual_seed(1))
    assert a.shape == (64, 2, 2) and (a[..., 0] >= -1).all() and (a[..., 0] <= 1).all() and (a[..., 1] <= 5).all()
    np.testing.assert_allclose(pol.log_prob(obs, a).detach().numpy(), logp, rtol=1e-5, atol=1e-5)
    d, _ = pol.act(obs, deterministic=True)
    assert np.array_equal(d, pol.act(obs, deterministic=True)[0])


def test_discrete_log_probs_normalised():
    arch = Architecture(obs_dim=3, state_dim=4, n_agents=2, action=ActionSpec("discrete", n=3))
    pol = Policy(arch)
    obs = np.zeros((5, 2, 3), np.float32)
    total = sum(pol.log_prob(obs, np.full((5, 2), k)).exp() for k in range(3))
    np.testing.assert_allclose(total.detach().numpy(), 1.0, rtol=1e-6)


def test_gae_matches_hand_computation_and_masks_finished_agents():
    T = 3
    rewards = np.array([[[1.0, 1.0], [1.0, 0.0], [1.0, 0.0]]])
    active = np.array([[[1, 1], [1, 0], [1, 0], [0, 0]]], dtype=bool)  # agent 1 finishes after step 0
    values = np.array([[[0.5, 0.5], [0.5, 9.0], [0.5, 9.0], [2.0, 9.0]]])
    ep = Episodes(obs=None, features=None, states=None, actions=None, log_probs=None, env_rewards=rewards,
                  rewards=rewards, active=active, lengths=np.array([3]), success=np.array([False]),
                  truncated=np.array([True]), signals={}, params=None, seeds=None, values=values)
    g, lam = 0.9, 0.8
    adv, ret = gae(ep, g, lam)
    d2 = 1 + g * 2.0 - 0.5  # truncated: bootstrap V(s_3)
    d1 = 1 + g * 0.5 - 0.5
    d0 = 1 + g * 0.5 - 0.5
    want0 = [d0 + g * lam * (d1 + g * lam * d2), d1 + g * lam * d2, d2]
    np.testing.assert_allclose(adv[0, :, 0], want0)
    assert adv[0, 0, 1] == pytest.approx(1 - 0.5)  # terminal for agent 1: no bootstrap
    assert (adv[0, 1:, 1] == 0).all()
    np.testing.assert_allclose(ret, adv + values[:, :T])


def test_ppo_update_moves_towards_positive_advantage_only_where_selected():
    torch.manual_seed(0)
    arch = Architecture(obs_dim=2, state_dim=2, n_agents=1, action=ActionSpec("discrete", n=2), agent_id=False)
    pol, crit = Policy(arch), Critic(arch)
    x = torch.zeros(64, 2)
    acts = torch.ones(64, dtype=torch.long)
    with torch.no_grad():
        logp = pol.log_prob_features(x, acts)
    adv = torch.ones(64)
    s = Samples(x, acts, logp, adv, torch.zeros(64), torch.zeros(64, 3), torch.zeros(64))
    before = logp[0].item()
    ppo_update(pol, crit, make_optimizer(pol, crit, 1e-2), s, PPOConfig(epochs=5, minibatch_size=16,
               normalize_advantage=False), torch.Generator().manual_seed(0))
    assert pol.log_prob_features(x[:1], acts[:1]).item() > before
    empty = s.select(adv < 0)
    assert len(empty) == 0 and ppo_update(pol, crit, make_optimizer(pol, crit, 1e-2), empty, PPOConfig(),
                                          torch.Generator())["samples"] == 0


def test_training_twice_with_the_same_seed_gives_identical_checkpoints(tmp_path):
    cfg = small_cfg()
    train_policy(cfg, tmp_path / "a", progress=False)
    train_policy(cfg, tmp_path / "b", progress=False)
    for f in ("actor.pt", "critic.pt"):
        sa = torch.load(tmp_path / "a" / f, weights_only=True)
        sb = torch.load(tmp_path / "b" / f, weights_only=True)
        assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert (tmp_path / "a" / "train_log.csv").read_text().splitlines()[1].split(",")[:5] == \
        (tmp_path / "b" / "train_log.csv").read_text().splitlines()[1].split(",")[:5]
    train_policy(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=1)), tmp_path / "c", progress=False)
    sa = torch.load(tmp_path / "a" / "actor.pt", weights_only=True)
    sc = torch.load(tmp_path / "c" / "actor.pt", weights_only=True)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_continued_training_starts_from_the_checkpoint_and_keeps_one_log(tmp_path):
    cfg = small_cfg()
    train_policy(cfg, tmp_path / "a", progress=False)
    first = read_log(tmp_path / "a" / "train_log.csv")
    assert len(first) == cfg.train.iterations  # a checkpoint (every 2) does not stop training
    more = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, iterations=2, seed=5))
    _, _, meta = train_policy(more, tmp_path / "b", progress=False, init=tmp_path / "a")
    rows = read_log(tmp_path / "b" / "train_log.csv")
    assert rows[:len(first)] == first and len(rows) == len(first) + 2
    assert [r["iteration"] for r in rows] == list(range(1, len(rows) + 1))
    assert rows[-1]["env_steps"] > first[-1]["env_steps"] and meta["steps"] == rows[-1]["env_steps"]
    assert meta["iterations"] == len(rows) and not (tmp_path / "b" / "train_log_continued.csv").exists()
    # continuing = starting from the checkpoint's weights: zero more iterations leaves them as they are
    none = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, iterations=0))
    train_policy(none, tmp_path / "c", progress=False, init=tmp_path / "a")
    sa = torch.load(tmp_path / "a" / "actor.pt", weights_only=True)
    sc = torch.load(tmp_path / "c" / "actor.pt", weights_only=True)
    assert all(torch.equal(sa[k], sc[k]) for k in sa)


def test_grid_policy_reaches_goal_from_95pct_of_reachable_starts(tmp_path):
    """The full gridworld config, trained from scratch (about 15 s here)."""
    cfg = load_config("configs/gridworld.toml")
    policy, _, _ = train_policy(cfg, tmp_path / "p", progress=False)
    env = env_from(cfg, 1)
    starts = env.param_space.enumerate()
    ev = evaluate_policy(cfg, policy, params=starts)
    sol = env.exact_solution(specs_from(cfg))
    assert np.array_equal(sol.params, starts)
    assert ev.success[sol.goal_reachable].mean() >= 0.95
    # reward-optimised, not safe: it does walk through the flame from rows 4-5
    assert ev.violated["flame"].any()


def test_shipped_policy_loads_and_meets_the_target():
    policy, critic, cfg, meta = load_policy("policies/gridworld")
    env = env_from(cfg, 1)
    ev = evaluate_policy(cfg, policy, params=env.param_space.enumerate())
    sol = env.exact_solution(specs_from(cfg))
    assert ev.success[sol.goal_reachable].mean() >= 0.95
    assert meta["steps"] > 0 and "command" in meta


def test_checkpoint_errors_are_clear(tmp_path):
    with pytest.raises(CheckpointError, match="no checkpoint directory"):
        load_checkpoint(tmp_path / "missing")
    cfg = small_cfg(iterations=0)
    env = env_from(cfg, 1)
    arch = architecture_for(env, cfg)
    pol, crit = new_networks(arch, 0)
    save_checkpoint(tmp_path / "ok", pol, crit, {"env": {"id": "gridworld"}, "config": cfg.to_dict()})
    (tmp_path / "ok" / "critic.pt").unlink()
    with pytest.raises(CheckpointError, match="lacks critic.pt"):
        load_checkpoint(tmp_path / "ok")
    save_checkpoint(tmp_path / "ok", pol, crit, {"env": {"id": "gridworld"}, "config": cfg.to_dict()})
    other = dataclasses.replace(arch, obs_dim=arch.obs_dim + 1)
    with pytest.raises(CheckpointError, match="obs_dim"):
        load_checkpoint(tmp_path / "ok", expect=other)
    meta = json.loads((tmp_path / "ok" / "meta.json").read_text())
    meta["architecture"]["hidden"] = [32, 32]
    (tmp_path / "ok" / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="does not match the architecture"):
        load_checkpoint(tmp_path / "ok")
    (tmp_path / "ok" / "actor.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="weights-only"):
        load_checkpoint(tmp_path / "ok")


def test_param_starts_and_deterministic_rollout_repeat():
    cfg = small_cfg()
    env = env_from(cfg, 4)
    pol, crit = new_networks(architecture_for(env, cfg), 0)
    params = np.array([[1, 0, 2, 1], [4, 0, 5, 0]], float)
    runs = [collect_episodes(env, pol, ParamStarts(params, order="cycle"), np.random.default_rng(0),
                             deterministic=True, critic=crit, specs=specs_from(cfg)) for _ in range(2)]
    assert np.array_equal(runs[0].params, [[1, 0, 2, 1], [4, 0, 5, 0]] * 2)
    assert np.array_equal(runs[0].actions, runs[1].actions) and np.array_equal(runs[0].values, runs[1].values)
    assert runs[0].robustness["flame"].shape == (4, runs[0].actions.shape[1] + 1, 2)


def test_ppo_update_survives_outlier_ratios_and_skips_non_finite_minibatches():
    arch = Architecture(obs_dim=3, n_agents=2, action=ActionSpec("box", 0, (-1.0, -1.0), (1.0, 1.0)), hidden=(8,),
                        agent_id=False, critic="local", state_dim=6)
    torch.manual_seed(0)
    pol, crit = Policy(arch), Critic(arch)
    n = 64
    feats = torch.randn(n, 3)
    actions = torch.full((n, 2), 1.0 - 1e-7)  # saturated: the recomputed log-prob is far from the behaviour one
    base = dict(features=feats, critic_features=torch.randn(n, 3), actions=actions,
                behaviour_log_prob=torch.full((n,), -50.0), advantages=torch.randn(n), returns=torch.randn(n),
                old_values=torch.zeros(n))
    for dual in (0.0, 3.0):
        p2 = Policy(arch)
        p2.load_state_dict(pol.state_dict())
        out = ppo_update(p2, crit, make_optimizer(p2, crit, 1e-3), Samples(**base), PPOConfig(dual_clip=dual),
                         torch.Generator().manual_seed(0))
        assert all(torch.isfinite(v).all() for v in p2.state_dict().values()) and np.isfinite(out["policy_loss"])
    bad = Samples(**{**base, "advantages": torch.full((n,), float("nan"))})
    p3 = Policy(arch)
    p3.load_state_dict(pol.state_dict())
    out = ppo_update(p3, crit, make_optimizer(p3, crit, 1e-3), bad, PPOConfig(normalize_advantage=False),
                     torch.Generator().manual_seed(0))
    assert out["skipped_minibatches"] > 0
    assert all(torch.equal(a, b) for a, b in zip(p3.state_dict().values(), pol.state_dict().values(), strict=True))


def test_param_starts_jitter_stays_near_the_rows_and_valid():
    from marlrefine.envs import make_env

    env = make_env("cacc", 200)
    row = np.array([[4.9, 2.9, 0.95, -0.95]])
    start = ParamStarts(row, np.zeros(1, np.int64), order="random", jitter=0.05)
    _, params, _ = start(env, np.random.default_rng(0))
    span = env.param_space.high - env.param_space.low
    moved = ~(params == row).all(axis=1)
    assert 0.3 < moved.mean() < 0.7  # about half of the copies move
    assert (np.abs(params - row) <= 0.05 * span + 1e-12).all() and env.param_space.valid(params).all()
    _, again, _ = start(env, np.random.default_rng(0))
    assert np.array_equal(params, again)
