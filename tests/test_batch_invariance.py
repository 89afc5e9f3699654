"""A counterexample replays alone: the acting forward pass is batch-invariant (Policy.act), so a
store's records, replayed one by one or in shuffled batches of another size, give exactly the
robustness the campaign stored at its batch size."""

import dataclasses

import numpy as np
import pytest

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.store import read_records
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.evaluate import rollout_outcomes
from marlrefine.rl.networks import ActionSpec, Architecture, Policy


@pytest.mark.parametrize("kind", ["box", "discrete"])
def test_an_observation_acts_the_same_in_any_batch_at_any_row(kind):
    action = ActionSpec("box", low=(-1.0, -2.0), high=(1.0, 2.0)) if kind == "box" else ActionSpec("discrete", n=5)
    policy = Policy(Architecture(obs_dim=11, state_dim=4, n_agents=3, action=action, hidden=(64, 64)))
    obs = np.random.default_rng(0).normal(size=(300, 3, 11)).astype(np.float32)
    a_all, logp_all = policy.act(obs, deterministic=True)
    rng = np.random.default_rng(1)
    for size in [1, 2, 3, 5, 7, 22, 64, 65, 129]:
        rows = rng.permutation(len(obs))[:size]
        a, logp = policy.act(obs[rows], deterministic=True)
        assert np.array_equal(a, a_all[rows]) and np.array_equal(logp, logp_all[rows]), size


def shipped(env_id: str, budget: int, batch: int):
    cfg = load_config(f"configs/{env_id}.toml")
    opts = {**cfg.env.options, "n_workers": 1} if "n_workers" in cfg.env.options else cfg.env.options
    cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options=opts),
                              falsify=dataclasses.replace(cfg.falsify, method="random", budget=budget, batch=batch))
    policy, _, _ = load_checkpoint(f"policies/{env_id}")
    return cfg, policy


@pytest.mark.parametrize("env_id,budget,batch", [("cacc", 24, 8), ("multiwalker", 12, 4), ("ant", 8, 4)])
def test_every_stored_record_replays_alone_and_in_shuffled_batches(env_id, budget, batch, tmp_path):
    if env_id == "ant":
        pytest.importorskip("mujoco")
        pytest.importorskip("gymnasium_robotics")
    cfg, policy = shipped(env_id, budget, batch)
    spec = cfg.specs[0]
    falsify_policy(cfg, policy, tmp_path, [spec.name], progress=False, plots=False)
    records = read_records(tmp_path / "falsify" / f"{spec.name}.jsonl")
    assert len(records) == budget
    specs = {s.name: s for s in specs_from(cfg)}
    names = env_from(cfg, 1).param_space.names
    params = np.array([[r["params"][n] for n in names] for r in records], dtype=np.float64)
    seeds = np.array([r["seed"] for r in records], dtype=np.int64)
    stored = np.array([r["robustness"] for r in records])

    def replayed(rows: np.ndarray, size: int) -> np.ndarray:
        env = env_from(cfg, size)
        out = rollout_outcomes(env, policy, [specs[spec.name]], params[rows], seeds[rows],
                               deterministic=cfg.falsify.deterministic)
        return out.specs[spec.name].robustness

    alone = np.concatenate([replayed(np.array([k]), 1) for k in range(len(records))])
    assert np.array_equal(alone, stored), np.abs(alone - stored).max()
    order = np.random.default_rng(0).permutation(len(records))
    shuffled = np.concatenate([replayed(part, 3) for part in np.array_split(order, int(np.ceil(len(order) / 3)))])
    assert np.array_equal(shuffled, stored[order]), np.abs(shuffled - stored[order]).max()


def test_an_episodes_values_are_the_same_collected_alone_or_in_an_odd_batch():
    """V(s_t) of s_0..s_len comes from the states alone, not from the batch they were collected in:
    7 CACC episodes of 22 steps together (a (7, 23, 3) value tensor, whose last values would take
    the elementwise ops' scalar tail) and each alone give the same bits."""
    from marlrefine.experiment import load_policy
    from marlrefine.rl.rollout import ParamStarts, collect_episodes

    policy, critic, cfg, _ = load_policy("policies/cacc")
    env = env_from(cfg, 7, horizon=22)
    params = env.param_space.sample(7, np.random.default_rng(3))
    seeds = np.arange(7)
    together = collect_episodes(env, policy, ParamStarts(params, seeds, order="cycle"), np.random.default_rng(0),
                                deterministic=True, critic=critic)
    for k in range(7):
        one = ParamStarts(params[k:k + 1], seeds[k:k + 1], order="cycle")
        alone = collect_episodes(env_from(cfg, 1, horizon=22), policy, one, np.random.default_rng(0),
                                 deterministic=True, critic=critic)
        n = alone.lengths[0]
        assert together.lengths[k] == n
        assert np.array_equal(together.values[k, : n + 1], alone.values[0, : n + 1]), k
        assert (together.values[k, n + 1:] == together.values[k, n]).all()  # frozen after the end


def test_a_large_forward_pass_in_blocks_gives_each_row_what_a_small_batch_gives():
    """forward_in_blocks (the critic over a whole collection) splits the rows into padded blocks;
    each row's value is bit for bit the one it gets in a batch of 64, across block edges and in
    the padded last block."""
    import torch

    from marlrefine.rl.networks import FORWARD_BLOCK, Critic, forward_in_blocks

    critic = Critic(Architecture(obs_dim=11, state_dim=36, n_agents=3, action=ActionSpec("discrete", n=5)))
    n = 2 * FORWARD_BLOCK + 37
    rows = torch.as_tensor(np.random.default_rng(0).normal(size=(n, 39)).astype(np.float32))
    with torch.inference_mode():
        blocked = forward_in_blocks(critic, rows)
        assert blocked.shape == (n,)
        for start in (0, FORWARD_BLOCK - 32, FORWARD_BLOCK, 2 * FORWARD_BLOCK - 64, n - 64):
            small = critic(rows[start:start + 64])
            assert torch.equal(blocked[start:start + 64], small), start
        assert torch.equal(forward_in_blocks(critic, rows[:100]), blocked[:100])  # one block
        assert forward_in_blocks(critic, rows[:0]).shape == (0,)
