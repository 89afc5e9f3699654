"""Falsification methods side by side on the grid-world policy (ARCH-COMP style).

For each spec and method, ``--seeds`` campaigns of ``--budget`` evaluations:
recall of the exact counterexample set (distinct counterexamples found /
all counterexamples, from evaluating every start), falsification rate
(campaigns with at least one counterexample), mean and median evaluations to
the first counterexample; then the time of one BO step (GP fit + acquisition)
at 50, 100 and 200 observations. ``bo`` is ``[falsify] acquisition = "qlogei"`` (joint q-batch log-EI),
``bo-fast`` is ``acquisition = "fast"``, the default (warm-started per-conjunct GPs, per-candidate
log-EI, greedy batch). torch runs on one thread, as the CLI does.

Usage: python benchmarks/falsification.py [--seeds 10] [--budget 100] [--batch 8]
       [--methods bo bo-fast random sobol]
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.envs.base import ParamSpace
from marlrefine.experiment import load_policy
from marlrefine.falsify import BOFalsifier, make_falsifier
from marlrefine.falsify.campaign import Campaign, distinct_counterexamples, exhaustive_counterexamples, run_campaign
from marlrefine.falsify.store import EvaluationStore
from marlrefine.parallel import LocalEvaluator


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="policies/gridworld")
    ap.add_argument("--config", default="configs/gridworld.toml")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--budget", type=int, default=100)
    ap.add_argument("--batch", type=int, default=8)
    ap.add_argument("--methods", nargs="+", default=["bo", "bo-fast", "random", "sobol"])
    args = ap.parse_args()
    torch.set_num_threads(1)  # as the CLI: two threads per process on two busy cores ran BO 10x slower
    policy, _, _, _ = load_policy(args.policy)
    cfg = load_config(args.config)
    f = cfg.falsify
    env = env_from(cfg, args.batch)
    truth = exhaustive_counterexamples(env_from(cfg, 128), policy, specs_from(cfg))
    space = env.param_space
    print(f"policy {args.policy}; {len(space.enumerate())} valid starts; exact counterexamples: "
          + ", ".join(f"{k} {len(v)}" for k, v in truth.items()))
    print(f"{args.seeds} seeds x budget {args.budget}, batch {args.batch}\n")
    header = "| spec | method | recall (distinct) | falsification rate | evals to first: mean | median | seconds/campaign |"
    print(header)
    print("|---|---|---|---|---|---|---|")
    with tempfile.TemporaryDirectory() as tmp:
        for spec in specs_from(cfg):
            exact = {tuple(p) for p in truth[spec.name].astype(int)}
            for method in args.methods:
                recalls, firsts, falsified, secs = [], [], 0, []
                for seed in range(args.seeds):
                    fa = falsifier(method, space, seed, f)
                    store = EvaluationStore(Path(tmp) / f"{spec.name}-{method}-{seed}.jsonl", {"seed": seed})
                    t0 = time.perf_counter()
                    res = run_campaign(LocalEvaluator(env, policy, spec),
                                       Campaign(spec, fa, store, args.budget, args.batch, seed))
                    secs.append(time.perf_counter() - t0)
                    found = {tuple(int(v) for v in r["params"].values())
                             for r in distinct_counterexamples(res.records, space, f.exclusion_radius)}
                    assert found <= exact
                    recalls.append(len(found) / max(len(exact), 1))
                    if res.first_counterexample is not None:
                        falsified += 1
                        firsts.append(res.first_counterexample)
                mean_first = f"{np.mean(firsts):.1f}" if firsts else "-"
                med_first = f"{statistics.median(firsts):.1f}" if firsts else "-"
                print(f"| {spec.name} | {method} | {np.mean(recalls):.3f} ± {np.std(recalls):.3f} | "
                      f"{falsified}/{args.seeds} | {mean_first} | {med_first} | {np.mean(secs):.2f} |", flush=True)
    print("\nBO step (GP fit + acquisition over the candidate set, q = 8), continuous 6-D toy space, 2 conjuncts;")
    print("as in a campaign, the step after n - 8 observations is timed (fast: warm-started from it):")
    space6 = ParamSpace([f"p{k}" for k in range(6)], [0] * 6, [1] * 6)

    def toy(X):
        return np.stack([np.sin(5 * X[:, 0]) + X[:, 1] - 0.3, np.cos(3 * X[:, 2]) * X[:, 3]], 1)

    for acquisition in ("qlogei", "fast"):
        for n_obs in (50, 100, 200):
            rng = np.random.default_rng(0)
            fa = BOFalsifier(space6, seed=0, initial=10, acquisition=acquisition)
            X = rng.uniform(size=(n_obs - 8, 6))
            fa.tell(X, toy(X))
            first = fa.ask(8)
            fa.tell(first, toy(first))
            t0 = time.perf_counter()
            fa.ask(8)
            print(f"  {acquisition}, {n_obs} observations: {time.perf_counter() - t0:.2f} s")
    for acquisition in ("qlogei", "fast"):
        rng = np.random.default_rng(0)
        fa = BOFalsifier(space, seed=0, acquisition=acquisition)
        X = space.sample(92, rng)
        fa.tell(X, rng.normal(size=(92, 2)))
        fa.tell(fa.ask(8), rng.normal(size=(8, 2)))
        t0 = time.perf_counter()
        fa.ask(8)
        print(f"  {acquisition}, grid world (625 candidates), 100 observations: {time.perf_counter() - t0:.2f} s")


def falsifier(method: str, space, seed: int, f):
    """``bo``: the joint q-batch log-EI (``qlogei``); ``bo-fast``: the ``fast`` acquisition."""
    if method in ("bo", "bo-fast"):
        return make_falsifier("bo", space, seed, **{**f.bo_options(),
                                                    "acquisition": "fast" if method == "bo-fast" else "qlogei"})
    return make_falsifier(method, space, seed)


if __name__ == "__main__":
    main()
