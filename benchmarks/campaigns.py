"""Every spec's falsification campaign in one rollout per round, against one campaign after another.

Both sides run the config's ``[falsify]`` campaigns (BO by default) on the shipped policy in this
process, with the same seeds: "one after another" evaluates each spec's batch of q in an env of q
copies (``run_campaign`` with a ``LocalEvaluator``, as falsification did before), "together" steps
every spec's batch in one env of q x S copies (``run_campaigns_together``, what ``falsify`` and
``run`` do now). The stores are compared byte for byte; then seconds and the ratio are printed.

Usage: python benchmarks/campaigns.py [--config configs/cacc.toml] [--budget 200]
"""

import argparse
import tempfile
import time
from pathlib import Path

import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.falsification import open_campaign
from marlrefine.falsify.campaign import run_campaign, run_campaigns_together
from marlrefine.parallel import LocalEvaluator
from marlrefine.rl.checkpoint import load_checkpoint


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--config", default="configs/cacc.toml")
    ap.add_argument("--budget", type=int, default=None, help="evaluations per spec (default: the config's)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config)
    f = cfg.falsify
    budget = args.budget or f.budget
    policy = load_checkpoint(cfg.run.policy)[0]
    specs = specs_from(cfg)
    identity = {"method": f.method, "seed": f.seed, "batch": f.batch, "deterministic": True, "policy": "bench",
                "env": {"id": cfg.env.id}}
    options = f.bo_options() if f.method == "bo" else {}
    seconds, stores = {}, {}
    with tempfile.TemporaryDirectory() as tmp:
        for side in ("one after another", "together"):
            run = Path(tmp) / side.replace(" ", "_")
            (run / "falsify").mkdir(parents=True)
            width = f.batch if side == "one after another" else f.batch * len(specs)
            env = env_from(cfg, width)
            campaigns = [open_campaign(spec, env.param_space, run, identity, budget, options) for spec in specs]
            t0 = time.perf_counter()
            if side == "one after another":
                for spec, campaign in zip(specs, campaigns, strict=True):
                    run_campaign(LocalEvaluator(env, policy, spec), campaign)
            else:
                run_campaigns_together(env, policy, campaigns)
            seconds[side] = time.perf_counter() - t0
            env.close()
            stores[side] = [(run / "falsify" / f"{s.name}.jsonl").read_bytes() for s in specs]
    print(f"{args.config}: {len(specs)} specs x {budget} evaluations ({f.method}, q = {f.batch})")
    print("| one after another | together | speed-up | same stores |")
    print("|---|---|---|---|")
    same = stores["one after another"] == stores["together"]
    print(f"| {seconds['one after another']:.1f} s | {seconds['together']:.1f} s | "
          f"{seconds['one after another'] / seconds['together']:.2f} x | {same} |")


if __name__ == "__main__":
    main()
