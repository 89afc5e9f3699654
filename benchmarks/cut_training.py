"""MAPPO from fresh networks for the same wall-clock time in three ways of collecting, one after
the other in one process: what each buys in return and success.

- **lock-step** (the shipped configs): B copies start together and the batch ends when the
  slowest episode ends; a copy whose episode ended idles;
- **refill** (``[train] refill = true``): a finished copy starts its next episode at once until it
  has stepped ``horizon`` times, and then waits for its last episode to end;
- **cut** (``refill = true, cut = true``): that last episode is cut at the budget and
  bootstrapped by the critic, so every copy steps exactly ``horizon`` times and none waits.

Each mode trains the env's ``[train]`` (its seed, copies, PPO) for ``--seconds`` of wall time
(whole iterations: it stops after the first iteration that ends past the budget), then its policy
is evaluated deterministically on the same ``--eval`` nominal starts (``nominal_draws`` with seed
12345): mean team return and task success. It also prints the env steps per second of training.
The three share the process and whatever else runs on the machine; run it on an idle machine.

Usage: python benchmarks/cut_training.py [--env cacc] [--seconds 120] [--eval 64]
"""

import argparse
import dataclasses
import time

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.rl.evaluate import rollout_outcomes
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.rollout import NominalStarts, nominal_draws

MODES = {"lock-step": {"refill": False, "cut": False}, "refill": {"refill": True, "cut": False},
         "cut": {"refill": True, "cut": True}}


def train_for(cfg, mode: str, seconds: float) -> tuple[MAPPOTrainer, float, int]:
    """The trainer after ``seconds`` of whole iterations in ``mode``, its wall time and iterations."""
    train = dataclasses.replace(cfg.train, **MODES[mode])
    env = env_from(cfg, train.num_envs)
    policy, critic = new_networks(architecture_for(env, cfg), train.seed)
    trainer = MAPPOTrainer(env, policy, critic, train, NominalStarts(), specs_from(cfg))
    t0, k = time.perf_counter(), 0
    while time.perf_counter() - t0 < seconds:
        k += 1
        trainer.iteration(k)
    return trainer, time.perf_counter() - t0, k


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--env", default="cacc", help="a config under configs/ (default cacc)")
    ap.add_argument("--seconds", type=float, default=120.0, help="wall-clock training budget per mode")
    ap.add_argument("--eval", type=int, default=64, help="nominal starts each final policy is evaluated on")
    ap.add_argument("--modes", nargs="+", default=list(MODES), choices=list(MODES))
    args = ap.parse_args()
    if args.seconds <= 0 or args.eval < 1:
        ap.error("--seconds must be > 0 and --eval at least 1")
    torch.set_num_threads(1)
    cfg = load_config(f"configs/{args.env}.toml")
    if "n_workers" in cfg.env.options:  # one process, as the throughput benchmarks
        cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options={**cfg.env.options, "n_workers": 1}))
    eval_env = env_from(cfg, min(args.eval, 64))
    params, seeds = nominal_draws(eval_env.param_space, args.eval, np.random.default_rng(12345))
    print(f"{args.env}: [train] num_envs = {cfg.train.num_envs}, horizon {eval_env.horizon}; "
          f"{args.seconds:.0f} s of training per mode, evaluated on {args.eval} nominal starts")
    print("| collection | iterations | env steps | seconds | env steps/s | last iteration's return "
          "| evaluated return | evaluated success |")
    print("|---|---|---|---|---|---|---|---|")
    for mode in args.modes:
        trainer, wall, k = train_for(cfg, mode, args.seconds)
        out = rollout_outcomes(eval_env, trainer.policy, (), params, seeds)
        print(f"| {mode} | {k} | {trainer.env_steps:,} | {wall:.0f} | {trainer.env_steps / wall:,.0f} | "
              f"{trainer.history[-1]['mean_return']:.1f} | {out.returns.mean():.1f} | {out.success.mean():.0%} |",
              flush=True)


if __name__ == "__main__":
    main()
