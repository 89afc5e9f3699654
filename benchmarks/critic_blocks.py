"""The critic's pass over a whole collection, in one piece and in blocks (2026-12-24).

``rollout.critic_values`` runs the critic on every state s_0..s_len of a collection. It ran as one
padded forward pass; it now runs in padded blocks of ``FORWARD_BLOCK`` rows
(``networks.forward_in_blocks``), whose activations stay in cache. ``mappo.episodes_to_samples``
built the critic's inputs for every padded step of the batch and kept the active ones; it now
builds them for the steps someone acts at. Both give the same bits.

One CACC collection as a trainer makes it (a fresh policy, 64 copies, refilled and cut at the
horizon), then each side timed in turn in one process: seconds (the median of ``--repeats``),
the ratio, and whether the outputs are identical.

Usage: python benchmarks/critic_blocks.py [--repeats 5]
"""

import argparse
import time
from unittest import mock

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.rl import rollout
from marlrefine.rl.mappo import episodes_to_samples
from marlrefine.rl.networks import padded_rows
from marlrefine.rl.rollout import NominalStarts, collect_episodes, critic_inputs, critic_values


def one_pass(net, rows):
    """The critic's pass as it was: all rows in one padded piece (patched in for ``forward_in_blocks``)."""
    return net(padded_rows(rows))[: rows.shape[0]]


def padded_critic_features(critic, ep) -> np.ndarray:
    """episodes_to_samples' critic inputs as they were: built on every padded step, then masked."""
    T = ep.actions.shape[1]
    mask = ep.active[:, :T]
    return critic.features(ep.states[:, :T], ep.obs[:, :T], ep.features[:, :T])[mask]


def acting_steps_critic_features(critic, ep) -> np.ndarray:
    """episodes_to_samples' critic inputs now (``critic_inputs`` on the acting steps), then masked."""
    mask = ep.active[:, :ep.actions.shape[1]]
    steps = mask.any(axis=-1)
    return critic_inputs(critic, ep, steps)[mask[steps]]


def seconds(fn, repeats: int):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config("configs/cacc.toml")
    env = env_from(cfg, 64)
    policy, critic = new_networks(architecture_for(env, cfg), 0)
    with torch.inference_mode():
        ep = collect_episodes(env, policy, NominalStarts(), np.random.default_rng(0), torch.Generator().manual_seed(0),
                              critic=critic, specs=specs_from(cfg), refill_steps=env.horizon, cut=True)
        rows = int((ep.lengths + 1).sum()) * env.n_agents
        with mock.patch.object(rollout, "forward_in_blocks", one_pass):
            old_v, old = seconds(lambda: critic_values(critic, ep), args.repeats)
        new_v, new = seconds(lambda: critic_values(critic, ep), args.repeats)
    old_f, old_cf = seconds(lambda: padded_critic_features(critic, ep), args.repeats)
    new_f, new_cf = seconds(lambda: acting_steps_critic_features(critic, ep), args.repeats)
    samples = episodes_to_samples(ep, 0.99, 0.95, critic)
    print(f"CACC, a fresh policy's cut collection: {len(ep.lengths)} episodes, {ep.num_steps:,} steps, "
          f"{rows:,} critic rows; median of {args.repeats}")
    print("| | before | now | speed-up | identical |")
    print("|---|---|---|---|---|")
    print(f"| critic_values | {old_v:.3f} s | {new_v:.3f} s | {old_v / new_v:.2f} x | {np.array_equal(old, new)} |")
    same = np.array_equal(old_cf, new_cf) and np.array_equal(new_cf, samples.critic_features.numpy())
    print(f"| episodes_to_samples' critic inputs | {old_f:.3f} s | {new_f:.3f} s | {old_f / new_f:.2f} x | {same} |")


if __name__ == "__main__":
    main()
