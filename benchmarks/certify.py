"""Certification on CACC: importance sampling against a large plain Monte Carlo reference.

1. The reference: ``--reference`` (10,000) i.i.d. uniform rollouts of the policy, Clopper–Pearson.
2. ``--seeds`` (10) importance-sampling certificates of ``--samples`` (2,000) rollouts in all:
   a BO campaign of ``--budget`` (200) evaluations on the spec (seeded like the certificate),
   whose lowest points start the sampler, then ``samples - budget`` certification rollouts. Per
   seed: the estimate, the interval, its width relative to the estimate, and whether it covers
   the reference estimate. ``is-cold`` is the same sampler without the campaign (all
   ``samples`` rollouts its own).
3. Plain Monte Carlo with the same ``--samples`` rollouts, same seeds: the same columns.

Every certificate is resumable under ``--out`` (default runs/bench_certify), so an interrupted
benchmark continues. torch runs on one thread, as the CLI does.

Usage: python benchmarks/certify.py [--policy policies/cacc] [--config configs/cacc.toml]
       [--reference 10000] [--samples 2000] [--seeds 10] [--out runs/bench_certify]
"""

import argparse
import json
import time
from pathlib import Path

import torch

from dataclasses import replace

from marlrefine.builders import env_from
from marlrefine.certify.campaign import certify_policy, falsification_hints
from marlrefine.config import CertifyConfig, load_config
from marlrefine.experiment import load_policy
from marlrefine.falsification import falsify_policy


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--policy", default="policies/cacc")
    ap.add_argument("--config", default="configs/cacc.toml")
    ap.add_argument("--reference", type=int, default=10_000)
    ap.add_argument("--samples", type=int, default=2_000)
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--spec", default="collision")
    ap.add_argument("--budget", type=int, default=200, help="BO evaluations whose lowest points start 'is'")
    ap.add_argument("--out", default="runs/bench_certify")
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = load_policy(args.policy)[0]
    cfg = load_config(args.config)
    out = Path(args.out)
    t0 = time.perf_counter()
    ref = certify_policy(cfg, policy, out / "reference", CertifyConfig(method="mc", samples=args.reference,
                                                                      seed=10_000), progress=False)
    r = ref[args.spec]
    print(f"policy {args.policy}, spec '{args.spec}'")
    print(f"reference: plain MC, {r['rollouts']} rollouts, {r['violations']} violations: p = {r['p']:.3g} "
          f"[{r['low']:.3g}, {r['high']:.3g}] ({time.perf_counter() - t0:.0f} s)\n")
    print("| method | seed | rollouts | violations | p | 95 % interval | width / p | covers the reference |")
    print("|---|---|---|---|---|---|---|---|")
    summary = {"reference": r, "runs": []}
    names = env_from(cfg, 1).param_space.names
    for method in ("is", "is-cold", "mc"):
        covered, widths = 0, []
        for seed in range(args.seeds):
            hints, samples = None, args.samples
            if method == "is":
                bo = replace(cfg, falsify=replace(cfg.falsify, method="bo", acquisition="fast", budget=args.budget,
                                                  seed=seed))
                falsify_policy(bo, policy, out / f"bo_seed{seed}", [args.spec], progress=False, plots=False)
                hints, samples = falsification_hints(out / f"bo_seed{seed}", names=names), args.samples - args.budget
            c = certify_policy(cfg, policy, out / f"{method}_seed{seed}",
                               CertifyConfig(method=method.split("-")[0], samples=samples, seed=seed),
                               progress=False, hints=hints)[args.spec]
            if method == "is":
                c = {**c, "rollouts": c["rollouts"] + args.budget}  # the campaign's rollouts count too
            width = (c["high"] - c["low"]) / c["p"] if c["p"] > 0 else float("inf")
            cov = c["low"] <= r["p"] <= c["high"]
            covered += cov
            widths.append(width)
            summary["runs"].append({"method": method, "seed": seed, **c, "relative_width": width, "covers": cov})
            print(f"| {method} | {seed} | {c['rollouts']} | {c['violations']} | {c['p']:.3g} | "
                  f"[{c['low']:.3g}, {c['high']:.3g}] | {width:.2f} | {'yes' if cov else 'no'} |")
        finite = sorted(w for w in widths if w != float("inf"))
        median = finite[len(finite) // 2] if finite else float("inf")
        print(f"\n{method}: the interval covers the reference in {covered} of {args.seeds} seeds; "
              f"median width / p = {median:.2f}\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=1, sort_keys=True))
    print(f"total {time.perf_counter() - t0:.0f} s; {out / 'summary.json'}")


if __name__ == "__main__":
    main()
