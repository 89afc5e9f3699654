"""The cost of batch-invariant acting (``Policy.act`` pads its rows to a multiple of
``networks.ROW_BLOCK``): the same rollouts and ``act`` calls with the padding on and off, in one
process, alternated so that machine load hits both sides alike.

For each env: ``collect_episodes`` with refill at B = 8 and 64 (the falsifier's and the
trainer's batch), deterministic, with the critic and the specs, as in ``benchmarks/rollout.py``;
and bare ``act`` calls on B = 1, 8, 64, 512 observations. Prints padded/plain time ratios
(1.00 = no cost).

Usage: python benchmarks/acting.py [--seconds 2] [--envs cacc multiwalker]
"""

import argparse
import dataclasses
import time

import numpy as np
import torch

import marlrefine.rl.networks as networks
from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.rl.rollout import NominalStarts, collect_episodes


def timed(fn, seconds: float) -> float:
    """Seconds per call of ``fn``, over at least ``seconds``."""
    calls, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds or calls == 0:
        fn()
        calls += 1
    return (time.perf_counter() - t0) / calls


def both_sides(fn, seconds: float, repeats: int = 3) -> tuple[float, float]:
    """(padded, plain) seconds per call, the two sides alternated ``repeats`` times."""
    padded_rows = networks.padded_rows
    sides: dict[str, list[float]] = {"padded": [], "plain": []}
    try:
        for _ in range(repeats):
            networks.padded_rows = padded_rows
            sides["padded"].append(timed(fn, seconds / repeats))
            networks.padded_rows = lambda rows: rows
            sides["plain"].append(timed(fn, seconds / repeats))
    finally:
        networks.padded_rows = padded_rows
    return min(sides["padded"]), min(sides["plain"])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--envs", nargs="+", default=["cacc", "multiwalker"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| env | what | padded | plain | padded/plain |")
    print("|---|---|---|---|---|")
    for name in args.envs:
        cfg = load_config(f"configs/{name}.toml")
        if "n_workers" in cfg.env.options:
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options={**cfg.env.options,
                                                                                     "n_workers": 1}))
        specs = specs_from(cfg)
        for B in (8, 64):
            env = env_from(cfg, B)
            policy, critic = new_networks(architecture_for(env, cfg), 0)

            def rollout(env=env, policy=policy, critic=critic, specs=specs):
                collect_episodes(env, policy, NominalStarts(), np.random.default_rng(0), critic=critic, specs=specs,
                                 deterministic=True, refill_steps=min(env.horizon, 200))

            padded, plain = both_sides(rollout, args.seconds * 3)
            print(f"| {name} | rollout B={B} | {padded * 1e3:.1f} ms | {plain * 1e3:.1f} ms | {padded / plain:.3f} |",
                  flush=True)
        env = env_from(cfg, 1)
        policy, _ = new_networks(architecture_for(env, cfg), 0)
        rng = np.random.default_rng(0)
        for B in (1, 8, 64, 512):
            obs = rng.normal(size=(B, policy.n_agents, policy.arch.obs_dim)).astype(np.float32)
            padded, plain = both_sides(lambda obs=obs, policy=policy: policy.act(obs, deterministic=True),
                                       args.seconds)
            print(f"| {name} | act B={B} | {padded * 1e6:.0f} µs | {plain * 1e6:.0f} µs | {padded / plain:.3f} |",
                  flush=True)


if __name__ == "__main__":
    main()
