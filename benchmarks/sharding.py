"""Sharded PettingZoo copies: policy-rollout env steps/s with n_workers = 1 and 2 (and more).

B copies run full episodes of a trained policy (``--policy``, deterministic, so copies live to
the horizon as in falsification and refinement), signals and critic states included. The
ratio n_workers=k / n_workers=1 is the speed-up from the worker processes; the trajectories
are identical for every n_workers (checked here too).

Usage: python benchmarks/sharding.py [--env multiwalker] [--policy runs/mw_train] [--envs 16]
       [--workers 1 2] [--episodes 2]
"""

import argparse
import time

import numpy as np
import torch

from marlrefine.envs import make_env
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.rollout import NominalStarts, collect_episodes


def rollout_rate(env_id: str, policy, critic, B: int, n_workers: int, episodes: int):
    env = make_env(env_id, B, n_workers=n_workers)
    rng, steps, returns = np.random.default_rng(0), 0, []
    t0 = time.perf_counter()
    for _ in range(episodes):
        ep = collect_episodes(env, policy, NominalStarts(), rng, None, critic=critic, deterministic=True)
        steps += ep.num_steps
        returns.append(ep.returns())
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate, np.concatenate(returns)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="multiwalker")
    ap.add_argument("--policy", default="policies/multiwalker_v0")
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--episodes", type=int, default=2, help="batches of B episodes per setting")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy, critic, _ = load_checkpoint(args.policy)
    results = {w: rollout_rate(args.env, policy, critic, args.envs, w, args.episodes) for w in args.workers}
    base = results[args.workers[0]]
    print(f"{args.env}, policy {args.policy}, B = {args.envs}, {args.episodes} x B episodes, env steps/s")
    print("| n_workers | steps/s | speed-up | same returns as n_workers=1 |")
    print("|---|---|---|---|")
    for w, (rate, ret) in results.items():
        print(f"| {w} | {rate:,.0f} | {rate / base[0]:.2f} | {np.array_equal(ret, base[1])} |")


if __name__ == "__main__":
    main()
