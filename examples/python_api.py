"""train -> evaluate -> falsify -> run, from Python (README "Python API"; a test runs it with
``QUICK=1``, which shortens every stage)."""

import dataclasses
import os
import sys

import torch

from marlrefine.config import load_config
from marlrefine.experiment import evaluate_policy, train_policy
from marlrefine.falsification import falsify_policy
from marlrefine.pipeline import run_pipeline

torch.set_num_threads(1)  # as the CLI does: BO and small MLPs are faster on one thread per process
out = sys.argv[1] if len(sys.argv) > 1 else "runs/python_api"
cfg = load_config("configs/gridworld.toml")
if os.environ.get("QUICK"):
    cfg = dataclasses.replace(
        cfg, train=dataclasses.replace(cfg.train, iterations=5),
        falsify=dataclasses.replace(cfg.falsify, budget=16, batch=8),
        refine=dataclasses.replace(cfg.refine, sub_iterations=5, update_rounds=2, type2_iterations=5, type2_rounds=1,
                                   baselines=False, retest=False, distance_episodes=32, guard_episodes=0),
        loop=dataclasses.replace(cfg.loop, max_rounds=1), certify=dataclasses.replace(cfg.certify, samples=64))

# 1. train π_old (MAPPO) into a checkpoint directory
policy, critic, meta = train_policy(cfg, f"{out}/policy", progress=False)
print(f"trained: return {meta['mean_return']:.2f}, success {meta['success_rate']:.0%}")

# 2. evaluate on 200 nominal starts: per-spec violation rates
outcomes = evaluate_policy(cfg, policy, episodes=200)
print("violation rate:", {name: round(float(v.mean()), 3) for name, v in outcomes.violated.items()})

# 3. falsify: one BO campaign per spec, resumable stores under OUT/falsify
campaigns = falsify_policy(cfg, policy, f"{out}/falsify", progress=False)
print("counterexamples:", {name: len(c.violations) for name, c in campaigns.items()})

# 4. the whole loop on that policy (the config's [run] policy names it)
cfg = dataclasses.replace(cfg, run=dataclasses.replace(cfg.run, policy=f"{out}/policy"))
metrics = run_pipeline(cfg, f"{out}/run", progress=False)
d = metrics["distance"]
print("classes:", metrics["classes"], f"| D_v {d['mean']:.2f} (normalised {d['normalised']['mean']:.3f})",
      "| loop:", "clean" if metrics["loop"]["clean"] else "not clean",
      f"after {metrics['loop']['refinement_rounds']} round(s)")
