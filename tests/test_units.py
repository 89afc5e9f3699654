"""Direct tests of small pieces the loop is built from: Alg. 2 with advantage 1 (Policy B), the
Type-2 keep-best selection, MixedStarts, the ``log`` surrogate, the typed records and seeds."""

import json

import numpy as np
import pytest
import torch

from marlrefine.config import load_config
from marlrefine.envs.gridworld import GridWorld
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.phases import SeedStreams
from marlrefine.records import Counterexample, Replay, Type1Result, Type2Result, params_array
from marlrefine.refine.shaping import ShapingConfig
from marlrefine.refine.type1 import PolicyUpdate, update_policy
from marlrefine.refine.type2 import SaddleStates, train_type2
from marlrefine.rl.mappo import TrainConfig
from marlrefine.rl.networks import ActionSpec, Architecture, Policy
from marlrefine.rl.ppo import PPOConfig, policy_surrogate
from marlrefine.rl.rollout import MixedStarts, ParamStarts, collect_episodes
from marlrefine.specs import Spec

SPECS = [Spec("flame", "local", "always(reward[i] + 2 >= 0)"), Spec("collision", "mutual", "always(dist[i,j] > 0)")]
STARTS = np.array([[5, 0, 5, 1], [4, 2, 5, 3]], float)


def grid_networks(seed):
    return new_networks(architecture_for(GridWorld(1), load_config("configs/gridworld.toml")), seed)


def sub_log_prob(policy, sub, env, seed=3):
    """Mean log π(a|s) of ``policy`` on π_sub's actions from the two starts."""
    ep = collect_episodes(env, sub, ParamStarts(STARTS, order="cycle"), np.random.default_rng(seed),
                          torch.Generator().manual_seed(seed))
    T = ep.actions.shape[1]
    mask = ep.active[:, :T]
    with torch.no_grad():
        logp = policy.log_prob_features(torch.as_tensor(ep.features[:, :T][mask]), torch.as_tensor(ep.actions[mask]))
    return float(logp.mean())


def test_policy_b_update_keeps_every_sample_and_moves_pi_old_towards_pi_sub():
    env = GridWorld(8)
    old, old_critic = grid_networks(0)
    sub, sub_critic = grid_networks(1)
    with torch.no_grad():  # π_sub mostly plays action 0
        sub.body[-1].bias.copy_(torch.tensor([3.0, 0.0, 0.0]))
    settings = PolicyUpdate(ppo=PPOConfig(lr=3e-3, epochs=4, minibatch_size=64), shaping=ShapingConfig(), rounds=3,
                            rollouts=1, gamma=0.99, lam=0.95, seed=0, advantage="one")
    before = sub_log_prob(old, sub, env)
    new, _, stats = update_policy(env, old, old_critic, sub, sub_critic, specs=SPECS, params=STARTS,
                                  seeds=np.zeros(2, np.int64), settings=settings)
    assert stats.positive == stats.samples > 0  # advantage 1: nothing is filtered out
    assert sub_log_prob(new, sub, env) > before + 0.2  # imitation of π_sub's actions
    assert sub_log_prob(old, sub, env) == before  # π_old itself is untouched (a copy is updated)
    ours = update_policy(env, old, old_critic, sub, sub_critic, specs=SPECS, params=STARTS,
                         seeds=np.zeros(2, np.int64),
                         settings=PolicyUpdate(**{**settings.__dict__, "advantage": "sub", "gate": "sample"}))
    assert ours[2].positive < ours[2].samples  # V_sub's advantage keeps only the positive samples
    with pytest.raises(ValueError, match="advantage must be"):
        PolicyUpdate(**{**settings.__dict__, "advantage": "two"})


def test_type2_returns_the_iterate_with_the_fewest_failures():
    env = GridWorld(4)
    policy, critic = grid_networks(0)
    ep = collect_episodes(env, policy, ParamStarts(STARTS, order="cycle"), np.random.default_rng(0), snapshots=True)
    snap = {k: v[[0, 1]] for k, v in ep.snapshots[1].items()}
    saddles = SaddleStates(np.arange(2), np.ones(2, int), snap, STARTS, np.zeros(2, np.int64))
    scripted = iter([5, 3, 4, 1, 2])  # start, then after iterations 2, 4, 6, 8
    seen = {}

    def failures(p):
        n = next(scripted)
        seen[n] = {k: v.clone() for k, v in p.state_dict().items()}
        return n

    cfg = TrainConfig(iterations=8, num_envs=4, checkpoint_every=2, ppo=PPOConfig(lr=1e-2, epochs=2))
    safe, _, trainer, kept = train_type2(env, policy, critic, saddles=saddles, specs=SPECS, train=cfg,
                                         shaping=ShapingConfig(), progress=False, failures=failures)
    assert kept == 6 and len(trainer.history) == 8
    assert all(torch.equal(v, seen[1][k]) for k, v in safe.state_dict().items())
    assert not all(torch.equal(v, seen[2][k]) for k, v in safe.state_dict().items())
    _, _, _, none_kept = train_type2(env, policy, critic, saddles=saddles, specs=SPECS, train=cfg,
                                     shaping=ShapingConfig(), progress=False)
    assert none_kept is None


def test_mixed_starts_draw_counterexamples_with_the_given_fraction_and_their_seeds():
    env = GridWorld(1)
    given, seeds = np.array([[5, 0, 5, 1]], float), np.array([77])
    rng = np.random.default_rng(0)
    p, s = MixedStarts(given, seeds, fraction=1.0).draw(env, rng, 50)
    assert (p == given).all() and (s == 77).all()
    p, s = MixedStarts(given, seeds, fraction=0.0).draw(env, np.random.default_rng(0), 500)
    assert env.param_space.valid(p).all() and not (p == given).all(axis=1).all() and (s != 77).all()
    p, s = MixedStarts(given, seeds, fraction=0.5).draw(env, np.random.default_rng(1), 2000)
    share = ((p == given).all(axis=1) & (s == 77)).mean()
    assert 0.45 < share < 0.55
    again = MixedStarts(given, seeds, fraction=0.5).draw(env, np.random.default_rng(1), 2000)
    assert np.array_equal(again[0], p) and np.array_equal(again[1], s)  # seeded


def test_log_surrogate_is_a_log_pi_inside_the_trust_region_and_zero_outside():
    cfg = PPOConfig(surrogate="log", clip=0.2)
    behaviour = torch.log(torch.tensor([0.5, 0.5, 0.5, 0.5]))
    logp = torch.log(torch.tensor([0.55, 0.7, 0.45, 0.3])).requires_grad_()
    adv = torch.tensor([1.0, 1.0, -1.0, -1.0])
    surrogate, ratio, _ = policy_surrogate(logp, behaviour, adv, 0.2, cfg)
    # ratios 1.1 (in), 1.4 with A > 0 (out: clipped), 0.9 (in), 0.6 with A < 0 (out)
    assert torch.allclose(ratio, torch.tensor([1.1, 1.4, 0.9, 0.6]))
    assert torch.allclose(surrogate, torch.stack([logp[0], torch.tensor(0.0), -logp[2], torch.tensor(0.0)]))
    surrogate.sum().backward()
    assert torch.allclose(logp.grad, torch.tensor([1.0, 0.0, -1.0, 0.0]))  # A·∇log π, not ρ·A·∇log π
    ratio_form, _, _ = policy_surrogate(logp.detach(), behaviour, adv, 0.2, PPOConfig(surrogate="ratio", clip=0.2))
    assert torch.allclose(ratio_form, torch.tensor([1.1, 1.2, -0.9, -0.8]))  # min(ρA, clip(ρ)A)


def test_records_round_trip_in_the_file_order():
    record = {"index": 3, "batch": 0, "batch_size": 8, "method": "bo", "params": {"row0": 5, "col0": 0},
              "seed": 11, "robustness": -1.0, "conjuncts": [-1.0], "violated": True, "violation_step": 2,
              "agents": [0]}
    c = Counterexample.from_evaluation("flame", record)
    assert list(c.to_json()) == ["spec", "params", "seed", "robustness", "conjuncts", "violation_step", "agents",
                                 "method", "index", "class", "corrected_by"]
    done = Counterexample.from_json({**c.to_json(), "class": "type1", "corrected_by": "type1",
                                     "violated_after_type1": False, "violated_after_type2": False})
    assert Counterexample.from_json(json.loads(json.dumps(done.to_json()))) == done
    params, seeds = params_array([record, c], ("col0", "row0"))
    assert params.tolist() == [[0.0, 5.0], [0.0, 5.0]] and seeds.tolist() == [11, 11]
    replay = Replay(np.array([True]), np.array([2]), np.array([False]), np.array([-3.5]))
    t1 = Type1Result(1, 2, 3, 4, {"type1_sub": 0.5}, replay)
    assert Type1Result.from_json(json.loads(json.dumps(t1.to_json()))).to_json() == t1.to_json()
    t2 = {"steps": 5, "rounds": [{"saddles": 2, "still_failing": 0, "kept_iteration": 10}], "seconds": 1.0,
          "saddle_times": [3, 4], "after": replay.to_json()}
    assert Type2Result.from_json(t2).to_json() == t2


def test_seed_streams_name_the_legacy_offsets_and_rounds_get_their_own():
    s = SeedStreams(7)
    assert (s.sub_init, s.ratio_update, s.baseline_a_init, s.measure, s.type2_anchor, s.type2_critic,
            s.type1_anchor, s.type2_round(2)) == (8, 9, 10, 11, 12, 13, 14, 27)
    assert s.for_round(0) == s
    rounds = [s.for_round(k).root for k in range(1, 6)]
    assert len(set(rounds)) == 5 and 7 not in rounds and rounds == [SeedStreams(7).for_round(k).root for k in range(1, 6)]


def test_trajectory_gate_keeps_whole_trajectories_whose_advantage_from_the_start_is_positive():
    """gate = "trajectory": an agent's samples are kept all together or not at all, by the sign of
    its return from s_0 minus V_sub(s_0); the per-sample gate keeps a different subset."""
    from marlrefine.refine.type1 import trajectory_advantage, trajectory_gate
    from marlrefine.rl.mappo import episodes_to_samples

    env = GridWorld(8)
    sub, sub_critic = grid_networks(1)
    ep = collect_episodes(env, sub, ParamStarts(STARTS, order="cycle"), np.random.default_rng(0),
                          torch.Generator().manual_seed(0), critic=sub_critic, specs=SPECS)
    gamma = 0.9
    ep.values[::2] -= 100.0  # every other episode's V_sub(s_0) far below its return: a positive advantage
    adv = trajectory_advantage(ep, gamma)
    T = ep.actions.shape[1]
    for b in range(ep.actions.shape[0]):  # by hand: Σ_t γ^t r_t (no bootstrap: no horizon cut here) - V(s_0)
        for m in range(2):
            live = ep.active[b, :T, m]
            want = (gamma ** np.arange(T))[live] @ ep.rewards[b, :T, m][live] - ep.values[b, 0, m]
            if ep.truncated[b]:
                want += gamma ** int(live.sum()) * ep.values[b, int(live.sum()), m]
            assert adv[b, m] == pytest.approx(want, rel=1e-6, abs=1e-6)  # values are float32
    keep = trajectory_gate(ep, gamma).numpy()
    samples = episodes_to_samples(ep, gamma, 0.95, sub_critic)
    assert keep.shape == (len(samples),)
    owner = np.broadcast_to(np.arange(ep.actions.shape[0])[:, None, None] * 2 + np.arange(2), ep.active[:, :T].shape)
    owner = owner[ep.active[:, :T]]
    for k in np.unique(owner):  # all or nothing per trajectory
        assert keep[owner == k].all() or not keep[owner == k].any()
    assert keep.any() and not keep.all()
    with pytest.raises(ValueError, match="gate must be"):
        PolicyUpdate(ppo=PPOConfig(), shaping=ShapingConfig(), rounds=1, rollouts=1, gamma=0.9, lam=0.9, seed=0,
                     gate="episode")


def test_exploring_mixture_log_prob_is_stored_and_is_the_importance_ratio():
    """ε > 0: the behaviour log-prob is log((1-ε)π + ε/n); the trust region stays centred on π
    (ratio 1 before an update) and the surrogate carries the weight π/μ <= 1/(1-ε)."""
    from marlrefine.rl.mappo import episodes_to_samples
    from marlrefine.rl.ppo import policy_surrogate

    env = GridWorld(16)
    pol, crit = grid_networks(2)
    eps = 0.3
    ep = collect_episodes(env, pol, ParamStarts(STARTS, order="cycle"), np.random.default_rng(0),
                          torch.Generator().manual_seed(0), critic=crit, epsilon=eps, mixture_log_prob=True)
    T = ep.actions.shape[1]
    mask = ep.active[:, :T]
    pi = np.exp(ep.log_probs[mask].astype(np.float64))
    mu = np.exp(ep.behaviour_log_probs[mask].astype(np.float64))
    np.testing.assert_allclose(mu, (1 - eps) * pi + eps / 3, rtol=1e-5)  # 3 grid actions
    plain = collect_episodes(env, pol, ParamStarts(STARTS, order="cycle"), np.random.default_rng(0),
                             torch.Generator().manual_seed(0), critic=crit, epsilon=eps)
    assert plain.behaviour_log_probs is None and np.array_equal(plain.actions, ep.actions)
    s = episodes_to_samples(ep, 0.99, 0.95, crit)
    with torch.no_grad():
        logp = pol.log_prob_features(s.features, s.actions)
    adv = torch.ones(len(s))
    sur, ratio, _ = policy_surrogate(logp, s.behaviour_log_prob, adv, 0.2, PPOConfig(), s.proximal_log_prob)
    np.testing.assert_allclose(ratio.numpy(), 1.0, atol=1e-5)  # centred on π, not on the mixture
    w = torch.exp(s.proximal_log_prob - s.behaviour_log_prob)
    np.testing.assert_allclose(sur.numpy(), w.numpy(), rtol=1e-5)
    assert (w <= 1 / (1 - eps) + 1e-5).all()
    same, _, _ = policy_surrogate(logp, s.proximal_log_prob, adv, 0.2, PPOConfig())  # no mixture: weight 1
    np.testing.assert_allclose(same.numpy(), ratio.numpy())
    box = Policy(Architecture(obs_dim=3, state_dim=3, n_agents=1, agent_id=False,
                              action=ActionSpec("box", low=(-1.0, 0.0), high=(1.0, 4.0))))
    lp = np.array([[-1.0]], np.float32)
    np.testing.assert_allclose(box.mixture_log_prob(lp, 0.2), np.log(0.8 * np.exp(-1.0) + 0.2 / 8.0), rtol=1e-6)
    assert box.mixture_log_prob(lp, 0.0) is lp


def test_corrected_on_both_bases():
    """Recoverable basis (ours) and the paper's, where an irrecoverable counterexample counts as not
    corrected: 185 found, 10 of them still violated after refinement -> 94.5 % (the paper's ant)."""
    from marlrefine.metrics import corrected_pct, corrected_pct_all

    violated_after = np.zeros(185, bool)
    violated_after[:10] = True  # e.g. the irrecoverable ones, violated at s_0 whatever the policy
    recoverable = np.ones(185, bool)
    recoverable[:10] = False
    assert corrected_pct(violated_after, recoverable) == 100.0
    assert corrected_pct_all(violated_after) == pytest.approx(100 * 175 / 185)
    assert round(corrected_pct_all(violated_after), 1) == 94.6  # the paper rounds (185 - 10) / 185 down to 94.5
    assert corrected_pct_all(np.zeros(0, bool)) == 100.0


def test_return_kept_is_below_one_for_a_lower_return_of_either_sign():
    """The ratio where π_old's return is positive (CACC, the ant, multiwalker, the grid world), and
    1 + (R_new - R_old) / |R_old| where it is a cost (MPE spread): a lower return keeps less."""
    from marlrefine.metrics import return_kept

    assert return_kept(88.4, 84.0) == 84.0 / 88.4 and return_kept(5.348, -5.019) == -5.019 / 5.348
    assert return_kept(-27.2, -54.4) == pytest.approx(0.0)  # twice the cost: nothing kept
    assert return_kept(-27.2, -28.56) == pytest.approx(0.95) and return_kept(-27.2, -13.6) == pytest.approx(1.5)
    assert return_kept(0.0, 3.0) is None
