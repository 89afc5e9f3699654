"""Certification on CACC: importance sampling against a large plain Monte Carlo reference.

1. The reference: ``--reference`` (10,000) i.i.d. uniform rollouts of the policy, Clopper–Pearson;
   then, since that many rollouts still see only a handful of violations, a stratified plain
   Monte Carlo reference: ``--box-rollouts`` (8,000) uniform rollouts inside the corner where
   every violation found lies (``--box``: unit-cube lower bounds of mid_offset and mid_speed),
   and the reference rollouts that fall outside it for the rest of the box:
   p = V_box p_box + (1 - V_box) p_out, each part binomial (its interval from the two
   Clopper–Pearson intervals, a conservative union).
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
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from marlrefine.builders import env_from, spec_from
from marlrefine.certify.campaign import certify_policy, falsification_hints
from marlrefine.certify.estimate import clopper_pearson
from marlrefine.config import CertifyConfig, load_config
from marlrefine.experiment import load_policy
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.campaign import evaluation_seed
from marlrefine.falsify.store import read_records
from marlrefine.records import params_array
from marlrefine.rl.evaluate import rollout_outcomes


def stratified_reference(cfg, policy, args, plain_store: Path) -> dict:
    """p = V p_box + (1 - V) p_out from uniform rollouts inside the box and the plain reference's
    rollouts outside it."""
    env = env_from(cfg, 64)
    space = env.param_space
    rng = np.random.default_rng(4242)
    u = rng.random((args.box_rollouts, space.dim))
    lo0, lo2 = args.box
    u[:, 0] = lo0 + (1 - lo0) * u[:, 0]
    u[:, 2] = lo2 + (1 - lo2) * u[:, 2]
    seeds = np.array([evaluation_seed(4242, k) for k in range(len(u))])
    inside = rollout_outcomes(env, policy, [spec_from(cfg, args.spec)], space.from_unit(u),
                              seeds).specs[args.spec].violated
    recs = read_records(plain_store)
    pu = space.to_unit(params_array(recs, space.names)[0])
    out_mask = ~((pu[:, 0] >= lo0) & (pu[:, 2] >= lo2))
    out_v = np.array([r["violated"][args.spec] for r in recs])[out_mask]
    vol = (1 - lo0) * (1 - lo2)
    kb, nb, ko, no = int(inside.sum()), len(inside), int(out_v.sum()), int(out_mask.sum())
    (bl, bh), (ol, oh) = clopper_pearson(kb, nb), clopper_pearson(ko, no)
    return {"p": vol * kb / nb + (1 - vol) * ko / no, "low": vol * bl + (1 - vol) * ol,
            "high": vol * bh + (1 - vol) * oh, "volume": vol, "box_violations": kb, "box_rollouts": nb,
            "out_violations": ko, "out_rollouts": no}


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
    ap.add_argument("--box", nargs=2, type=float, default=[0.97, 0.90],
                    help="unit-cube lower bounds of (mid_offset, mid_speed) of the stratum that holds the violations")
    ap.add_argument("--box-rollouts", type=int, default=8000)
    args = ap.parse_args()
    torch.set_num_threads(1)
    policy = load_policy(args.policy)[0]
    cfg = load_config(args.config)
    out = Path(args.out)
    t0 = time.perf_counter()
    ref = certify_policy(cfg, policy, out / "reference", CertifyConfig(method="mc", samples=args.reference,
                                                                      seed=10_000), progress=False)
    plain = ref[args.spec]
    print(f"policy {args.policy}, spec '{args.spec}'")
    print(f"plain MC: {plain['rollouts']} rollouts, {plain['violations']} violations: p = {plain['p']:.3g} "
          f"[{plain['low']:.3g}, {plain['high']:.3g}] ({time.perf_counter() - t0:.0f} s)")
    r = stratified_reference(cfg, policy, args, out / "reference" / "certify" / "rollouts.jsonl")
    print(f"stratified reference: box u0 >= {args.box[0]}, u2 >= {args.box[1]} (volume {r['volume']:.4g}): "
          f"{r['box_violations']} of {r['box_rollouts']} violate inside, {r['out_violations']} of "
          f"{r['out_rollouts']} outside; p = {r['p']:.3g} [{r['low']:.3g}, {r['high']:.3g}]\n")
    print("| method | seed | rollouts | violations | p | 95 % interval | width / p | covers the reference |")
    print("|---|---|---|---|---|---|---|---|")
    summary = {"plain_reference": plain, "reference": r, "runs": []}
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
            summary["runs"].append({**c, "method": method, "seed": seed, "relative_width": width, "covers": cov})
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
