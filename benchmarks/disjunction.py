"""BO on an ``or`` spec: one GP per predicate composed by max (the spec's tree) against one GP
on the composed robustness, and random search, on toy problems with a known violation region.

Each problem gives two predicate values a(x), b(x) on the unit square; the spec
``always(a > 0 or b > 0)`` is violated where both are negative. Per seed, a campaign of
``--budget`` evaluations (batch 4); the figure is the violations found. torch on one thread.

Usage: python benchmarks/disjunction.py [--seeds 10] [--budget 40]
"""

import argparse
import statistics

import numpy as np
import torch

from marlrefine.envs.base import ParamSpace
from marlrefine.falsify import make_falsifier
from marlrefine.specs import Spec

PROBLEMS = {
    # a ridge near x0 = 0.85 meets x1 above a wavy line (violated area about 0.05)
    "ridge": lambda x: np.stack([np.abs(x[:, 0] - 0.85) - 0.08, 0.75 - x[:, 1] + 0.3 * np.sin(6 * x[:, 0])], 1),
    # a steep cubic predicate dominates the max away from x0 < 0.12; b < 0 above x1 ~ 0.88 (area ~0.01)
    "corner": lambda x: np.stack([300 * (x[:, 0] - 0.12) ** 3, 0.88 - x[:, 1] + 0.05 * np.sin(8 * x[:, 0])], 1),
}


def campaign(mode: str, leaves, seed: int, budget: int) -> int:
    spec = Spec("either", "global", "always(a > 0 or b > 0)")
    space = ParamSpace(["x0", "x1"], [0, 0], [1, 1])
    if mode == "random":
        f = make_falsifier("random", space, seed=seed)
    else:
        extra = {"composition": spec.gp_tree} if mode == "per-predicate GPs" else {}
        f = make_falsifier("bo", space, seed=seed, initial=8, candidates=1024, exclusion_radius=0.03, **extra)
    for _ in range(budget // 4):
        x = f.ask(4)
        y = leaves(x)
        f.tell(x, y if mode == "per-predicate GPs" else y.max(1)[:, None], y.max(1) < 0)
    return int(f.violated.sum())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--budget", type=int, default=40)
    args = ap.parse_args()
    torch.set_num_threads(1)
    print(f"| problem | method | violations found in {args.budget} evaluations, mean ± sd over {args.seeds} seeds |")
    print("|---|---|---|")
    for name, leaves in PROBLEMS.items():
        for mode in ("per-predicate GPs", "one GP", "random"):
            found = [campaign(mode, leaves, seed, args.budget) for seed in range(args.seeds)]
            print(f"| {name} | {mode} | {statistics.mean(found):.1f} ± {statistics.stdev(found):.1f} |", flush=True)


if __name__ == "__main__":
    main()
