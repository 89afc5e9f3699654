"""BO's per-candidate posterior: BoTorch's joint ``gp.posterior`` against ``gp_marginal`` (the default).

The ``fast`` acquisition needs each candidate's posterior mean and standard deviation per
conjunct's GP. ``gp.posterior(X)`` builds the joint posterior of all N candidates, evaluating the
kernel between every pair of them (N = 4,096: 16.8 M entries, then an N x n x N product) for a
covariance whose diagonal is all the acquisition reads. ``marlrefine.falsify.bo.gp_marginal``
computes the N means and variances alone.

1. One GP fitted to n observations of a smooth 4-D function (as CACC's box), N candidates: the
   seconds of one posterior each way, alternated ``--repeats`` times in one process (median), and
   the largest differences (means: bit for bit; variances: relative).
2. Whole campaigns (``--campaign``): ``falsify_policy`` on ``--config`` with the shipped policy,
   every spec, 200 BO evaluations each, run with the joint posterior patched in and with the
   default, alternated; the seconds and whether the stores are byte-identical.

Usage: python benchmarks/bo_posterior.py [--repeats 5] [--campaign] [--config configs/cacc.toml]
"""

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

import marlrefine.falsify.bo as bo
from marlrefine.config import load_config
from marlrefine.experiment import load_policy
from marlrefine.falsification import falsify_policy


def joint_marginals(models: list, x: torch.Tensor) -> tuple[np.ndarray, np.ndarray]:
    """The marginals as before: BoTorch's joint posterior of the rows, its diagonal."""
    with torch.no_grad():
        posts = [gp.posterior(x) for gp in models]
        mean = np.stack([p.mean.squeeze(-1).numpy() for p in posts], -1)
        std = np.sqrt(np.stack([p.variance.squeeze(-1).clamp_min(1e-12).numpy() for p in posts], -1))
    return mean, std


def one_posterior(n: int, candidates: int, repeats: int) -> None:
    rng = np.random.default_rng(0)
    x = rng.uniform(size=(n, 4))
    y = np.sin(x @ np.array([[3.0], [1.0], [2.0], [0.5]])) + 0.1 * rng.standard_normal((n, 1))
    rows = torch.as_tensor(rng.uniform(size=(candidates, 4)))
    with torch.random.fork_rng():
        torch.manual_seed(0)
        models = bo.fit_conjunct_gps(x, y)
    times: dict[str, list[float]] = {"joint": [], "marginal": []}
    for _ in range(repeats):
        for name, f in (("joint", joint_marginals), ("marginal", bo.posterior_marginals)):
            t0 = time.perf_counter()
            f(models, rows)
            times[name].append(time.perf_counter() - t0)
    ref, (mean, std) = joint_marginals(models, rows), bo.posterior_marginals(models, rows)
    joint, marginal = statistics.median(times["joint"]), statistics.median(times["marginal"])
    print(f"| {n} | {candidates} | {joint:.3f} | {marginal:.3f} | {joint / marginal:.1f} x | "
          f"{np.abs(mean - ref[0]).max():.1e} | {(np.abs(std - ref[1]) / ref[1]).max():.1e} |", flush=True)


def campaigns(config: str, repeats: int) -> None:
    cfg = load_config(config)
    if not cfg.run.policy:
        raise SystemExit(f"{config} names no [run] policy to falsify")
    policy = load_policy(cfg.run.policy)[0]
    default = bo.posterior_marginals
    seconds: dict[str, list[float]] = {"joint": [], "marginal": []}
    same = True
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for name, f in (("joint", joint_marginals), ("marginal", default)):
                bo.posterior_marginals = f
                run = Path(tmp) / f"{name}{r}"
                t0 = time.perf_counter()
                falsify_policy(cfg, policy, run, progress=False, plots=False)
                seconds[name].append(time.perf_counter() - t0)
            bo.posterior_marginals = default
            for store in sorted((Path(tmp) / f"joint{r}" / "falsify").glob("*.jsonl")):
                same &= store.read_bytes() == (Path(tmp) / f"marginal{r}" / "falsify" / store.name).read_bytes()
    joint, marginal = statistics.median(seconds["joint"]), statistics.median(seconds["marginal"])
    print(f"\n{config}, {cfg.run.policy}, every spec x {cfg.falsify.budget} BO evaluations, {repeats} pair(s):")
    print("| joint posterior (before) | per-row marginals (default) | speed-up | byte-identical stores |")
    print("|---|---|---|---|")
    print(f"| {joint:.1f} s | {marginal:.1f} s | {joint / marginal:.2f} x | {same} |")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--campaign", action="store_true", help="also time whole campaigns (about 2 min a pair on CACC)")
    ap.add_argument("--campaign-repeats", type=int, default=1)
    ap.add_argument("--config", default="configs/cacc.toml")
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| observations | candidates | joint posterior (s) | marginals (s) | speed-up | mean: max diff "
          "| std: max rel diff |")
    print("|---|---|---|---|---|---|---|")
    for n in (50, 100, 200):
        one_posterior(n, 4096, args.repeats)
    if args.campaign:
        campaigns(args.config, args.campaign_repeats)


if __name__ == "__main__":
    main()
