"""CACC's nearest-way-point search: the window of each car gathered as one row, against the fancy index.

Every CACC step finds each car's nearest way-point among the 47 around its previous one. It used
to gather them by a (n, 3, 47) fancy index into the (N, 2) path and reduce the squared
differences over an axis of length 2; the env now gathers one row of a sliding-window view per
coordinate (``envs.cacc.path_windows``). The same arithmetic, so the same indices. Both searches
run the shipped policy's deterministic rollouts (``collect_episodes``, nominal starts, every spec,
B copies), alternated in one process: env steps per second, their ratio, and whether every array
of the two collections is identical.

Usage: python benchmarks/cacc_env.py [--copies 256] [--repeats 5]
"""

import argparse
import statistics
import time

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.envs.cacc import NEAREST_AHEAD, NEAREST_BEHIND
from marlrefine.experiment import load_policy
from marlrefine.rl.rollout import NominalStarts, collect_episodes


def fancy_index_nearest(env):
    """The search as it was: a (n, 3, W) fancy index into the path, summed over x and y."""
    window = np.arange(-NEAREST_BEHIND, NEAREST_AHEAD + 1)

    def nearest(car: np.ndarray, idx: np.ndarray) -> np.ndarray:
        cand = np.clip(idx[..., None] + window, 0, len(env.path) - 1)
        d2 = ((env.path[cand] - car[..., None, :2]) ** 2).sum(-1)
        return np.take_along_axis(cand, d2.argmin(-1)[..., None], -1)[..., 0]
    return nearest


def arrays(ep) -> list[np.ndarray]:
    return [ep.obs, ep.states, ep.actions, ep.rewards, ep.lengths, *ep.signals.values(), *ep.robustness.values()]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--copies", type=int, default=256)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config("configs/cacc.toml")
    policy = load_policy("policies/cacc")[0]
    specs = specs_from(cfg)
    envs = {"fancy index (before)": env_from(cfg, args.copies), "window rows (now)": env_from(cfg, args.copies)}
    old = envs["fancy index (before)"]
    old._nearest = fancy_index_nearest(old)
    rates: dict[str, list[float]] = {name: [] for name in envs}
    same = True
    for r in range(args.repeats):
        episodes = {}
        for name, env in envs.items():
            t0 = time.perf_counter()
            episodes[name] = collect_episodes(env, policy, NominalStarts(), np.random.default_rng(r), deterministic=True,
                                              specs=specs)
            rates[name].append(episodes[name].num_steps / (time.perf_counter() - t0))
        a, b = episodes.values()
        same &= all(np.array_equal(x, y) for x, y in zip(arrays(a), arrays(b)))
    before, now = (statistics.median(v) for v in rates.values())
    print(f"policies/cacc, deterministic rollouts of {args.copies} copies x {old.horizon} steps, {args.repeats} pairs:")
    print("| fancy index (before) | window rows (now) | speed-up | identical collections |")
    print("|---|---|---|---|")
    print(f"| {before:,.0f} env steps/s | {now:,.0f} env steps/s | {now / before:.2f} x | {same} |")


if __name__ == "__main__":
    main()
