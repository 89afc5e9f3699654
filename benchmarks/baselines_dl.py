"""The fine-tunes a user would try instead of C, at C's env steps, certified the same way (issue 28).

- **D**: π_old fine-tuned by PPO with the Type-1 penalty (β of Prop. 4.6) from starts drawn
  uniformly over the whole box (the nominal starts), no counterexample targeting;
- **L**: a Lagrangian fine-tune (MAPPO-L style): PPO on r − λ·c, c = 1 at every step whose state
  violates a spec, λ ≥ 0 raised by dual ascent on the share of violating episodes (budget 0).

Both start from π_old and V_old, use the run's ``[refine]`` trainer settings (copies, horizon, PPO)
and train until they have taken as many env steps as C's refinement did in the whole run (every
round's π_sub, Alg. 2 and Type-2, from ``metrics.json`` → ``cost``). Each is then certified like
the run's π_final (``[certify]``, its importance sampler started from π_old's campaign), and its
nominal return measured on the same 1000 nominal starts as π_old's and C's.

The return kept is ``metrics.return_kept``: the ratio of nominal returns where π_old's is positive,
and 1 + (R_new - R_old) / |R_old| where it is negative (MPE spread), so that below 1 is always a
lower return; the table gives the return itself beside it.

Usage: python benchmarks/baselines_dl.py RUN [RUN ...]   (finished `marlrefine run` directories)
"""

import argparse
import copy
import dataclasses
import json
from pathlib import Path

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.certify.campaign import certify_policy, falsification_hints
from marlrefine.config import load_config
from marlrefine.metrics import mean_return, return_kept
from marlrefine.refine.shaping import type1_reward, violation_terms
from marlrefine.rl.checkpoint import load_checkpoint
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.rollout import NominalStarts, nominal_draws

LAMBDA_LR = 5.0  # dual ascent step on the share of violating episodes


def lagrangian_reward(state: dict):
    """r − λ·c with c the per-step violation indicator of any spec (state["lambda"], updated outside)."""
    def shape(ep):
        violated, _, _ = violation_terms(ep)
        return ep.env_rewards - state["lambda"] * violated
    return shape


def fine_tune(cfg, old, old_critic, budget: int, kind: str, seed: int):
    """D or L from copies of π_old, V_old, until ``budget`` env steps; (policy, steps, λ or None)."""
    rc = cfg.refine
    env = env_from(cfg, rc.num_envs, **({"horizon": rc.refine_horizon} if rc.refine_horizon else {}))
    state = {"lambda": 0.0}
    reward = type1_reward(rc.shaping) if kind == "D" else lagrangian_reward(state)
    train = dataclasses.replace(rc.train_config(1, cfg.train), seed=seed)
    trainer = MAPPOTrainer(env, copy.deepcopy(old), copy.deepcopy(old_critic), train, NominalStarts(),
                           specs_from(cfg), reward)
    k = 0
    while trainer.env_steps < budget:
        k += 1
        trainer.iteration(k)
        if kind == "L":
            rate = max(trainer.violation_rates.values(), default=0.0)  # episodes violating a spec (at least)
            state["lambda"] = max(0.0, state["lambda"] + LAMBDA_LR * rate)
    env.close()
    return trainer.policy, trainer.env_steps, (state["lambda"] if kind == "L" else None)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+")
    ap.add_argument("--out", default="runs/bench_dl", help="where D's and L's certificates go")
    ap.add_argument("--steps", type=int, default=0, help="env steps of D and L (default: C's, from metrics.json)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rows = []
    for run in map(Path, args.runs):
        cfg = load_config(run / "config.toml")
        metrics = json.loads((run / "metrics.json").read_text())
        budget = args.steps or int(sum(metrics["cost"]["total"]["refinement_env_steps"]))
        old, old_critic, _ = load_checkpoint(cfg.run.policy)
        final, _, _ = load_checkpoint(run / "policies" / "final")
        env = env_from(cfg, min(cfg.refine.num_envs * 4, 256))
        nominal, seeds = nominal_draws(env.param_space, 1000, np.random.default_rng(12345))
        r_old = mean_return(env, old, nominal, seeds)
        hints = falsification_hints(run, names=env.param_space.names)
        out = {"run": run.as_posix(), "C steps": budget, "π_old return": r_old,
               "π_old": (metrics["certificate"]["old"]["any"], 1.0, r_old)}
        r_final = mean_return(env, final, nominal, seeds)
        out["C"] = (metrics["certificate"]["final"]["any"], return_kept(r_old, r_final), r_final)
        for kind in ("D", "L"):
            policy, steps, lam = fine_tune(cfg, old, old_critic, budget, kind, cfg.refine.seed)
            cert = certify_policy(cfg, policy, Path(args.out) / run.name / kind, progress=False, hints=hints)
            r_kind = mean_return(env, policy, nominal, seeds)
            out[kind] = (cert["any"], return_kept(r_old, r_kind), r_kind)
            out[f"{kind} steps"] = steps
            if lam is not None:
                out["L λ"] = lam
        env.close()
        rows.append(out)
        print(json.dumps(out, default=str, ensure_ascii=False), flush=True)
    print("\n| run | C's env steps | policy | certified P(any) [95 %] | return kept | nominal return |")
    print("|---|---|---|---|---|---|")
    for out in rows:
        for name in ("π_old", "C", "D", "L"):
            cert, kept, nominal_return = out[name]
            steps = out["C steps"] if name == "C" else out.get(f"{name} steps", "–")
            print(f"| {out['run']} | {steps} | {name} | {cert['p']:.4g} [{cert['low']:.4g}, {cert['high']:.4g}] | "
                  f"{kept:.3f} | {nominal_return:.4g} |")


if __name__ == "__main__":
    main()
