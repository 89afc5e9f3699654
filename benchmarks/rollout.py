"""Environment and training throughput (env steps per second, one env step = B copies x 1 step counted as B).

Raw stepping resets a finished copy at once, and the rollout and training collect with refill,
so every copy stays live until it has stepped ``horizon`` times; then it waits for the other
copies' last episodes (the "live copies" column). (Lock-step batches would compare idle time
still more: a fresh CACC policy crashes after a median 48 steps while its longest episode runs
570, so only 18 % of the batched copy-steps were live.)

For each env (multiwalker in one process): raw stepping with random actions at B = 1, 64, 1024; a policy rollout
(collect_episodes with a fresh 64-64 policy, B = 64); the same rollout with the env's shipped
policy (``policies/<env>``, the π_old that falsification, refinement and the certificate roll
out: its episodes mostly run to the horizon, so its copies stay live); MAPPO training
(collection + PPO update, B = 64, the env's config). Ratios rollout/raw and training/raw use raw
at B = 64. The rollout's live copies: live copy-steps over B x env steps (raw keeps 100 %).
The fresh policy's rollout and training again with ``cut`` (``[train] cut = true``): the episodes
still running when their copy has stepped ``horizon`` times are cut there and bootstrapped, so
every copy steps exactly ``horizon`` times and none waits (100 % live by construction).

Usage: python benchmarks/rollout.py [--seconds 3]
"""

import argparse
import dataclasses
import time
from pathlib import Path

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, load_policy, new_networks
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.rollout import NominalStarts, collect_episodes


def raw_steps_per_second(cfg, B: int, seconds: float) -> float:
    """Random actions; a copy whose episode ends is reset at once (``reset_copies``), so every
    copy is live at every step, as in the refilled rollout below."""
    env = env_from(cfg, B)
    rng = np.random.default_rng(0)
    space = env.action_space
    starts = NominalStarts()
    env.reset(seed=int(rng.integers(1 << 30)))
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        if hasattr(space, "n"):
            a = rng.integers(0, space.n, size=(B, env.n_agents))
        else:
            a = rng.uniform(space.low, space.high, size=(B, env.n_agents) + space.shape).astype(np.float32)
        _, _, done, _ = env.step(a)
        steps += B
        if done.any():
            index = np.flatnonzero(done)
            params, seeds = starts.draw(env, rng, len(index))
            env.reset_copies(index, seeds, params)
    return steps / (time.perf_counter() - t0)


def rollout_steps_per_second(cfg, B: int, seconds: float, shipped: Path | None = None,
                             cut: bool = False) -> tuple[float, float]:
    """``collect_episodes`` with refill (each copy steps ``horizon`` times per call): a fresh
    policy (or the ``shipped`` checkpoint), its critic and every spec's robustness, the collection
    a trainer makes. Also the share of the copies live per env step: a copy that has stepped
    ``horizon`` times is not refilled, and waits for the others' last episodes to end."""
    env = env_from(cfg, B)
    if shipped is None:
        policy, critic = new_networks(architecture_for(env, cfg), 0)
    else:
        policy, critic = load_policy(shipped)[:2]
    rng, gen = np.random.default_rng(0), torch.Generator().manual_seed(0)
    calls = 0
    step = env.step

    def counted_step(actions):
        nonlocal calls
        calls += 1
        return step(actions)

    env.step = counted_step
    steps, t0 = 0, time.perf_counter()
    while time.perf_counter() - t0 < seconds:
        ep = collect_episodes(env, policy, NominalStarts(), rng, gen, critic=critic, specs=specs_from(cfg),
                              refill_steps=env.horizon, cut=cut)
        steps += ep.num_steps
    return steps / (time.perf_counter() - t0), steps / (calls * B)


def training_steps_per_second(cfg, B: int, iterations: int, cut: bool = False) -> float:
    train = dataclasses.replace(cfg.train, num_envs=B, iterations=iterations, rollouts=1, refill=True, cut=cut)
    env = env_from(cfg, B)
    policy, critic = new_networks(architecture_for(env, cfg), 0)
    trainer = MAPPOTrainer(env, policy, critic, train, NominalStarts())
    t0 = time.perf_counter()
    trainer.train(None, progress=False)
    return trainer.env_steps / (time.perf_counter() - t0)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--iterations", type=int, default=5)
    ap.add_argument("--envs", nargs="+", default=["gridworld", "cacc", "multiwalker"])
    args = ap.parse_args()
    torch.set_num_threads(1)
    print("| env | raw B=1 | raw B=64 | raw B=1024 | policy rollout B=64 | rollout's live copies | rollout/raw "
          "| shipped policy's rollout (live copies) | its rollout/raw | MAPPO training B=64 | training/raw "
          "| cut rollout B=64 | its rollout/raw | cut training B=64 | its training/raw |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in args.envs:
        cfg = load_config(f"configs/{name}.toml")
        if "n_workers" in cfg.env.options:  # one process: the ratio is about our overhead, not sharding
            cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options={**cfg.env.options,
                                                                                     "n_workers": 1}))
        raw = {B: raw_steps_per_second(cfg, B, args.seconds) for B in (1, 64, 1024)}
        roll, live = rollout_steps_per_second(cfg, 64, args.seconds)
        shipped = Path("policies") / name
        if (shipped / "meta.json").exists():
            ship, ship_live = rollout_steps_per_second(cfg, 64, args.seconds, shipped)
            ship_cells = f"{ship:,.0f} ({ship_live:.0%}) | {ship / raw[64]:.2f}"
        else:
            ship_cells = "– | –"
        train = training_steps_per_second(cfg, 64, args.iterations)
        cut_roll = rollout_steps_per_second(cfg, 64, args.seconds, cut=True)[0]
        cut_train = training_steps_per_second(cfg, 64, args.iterations, cut=True)
        print(f"| {name} | {raw[1]:,.0f} | {raw[64]:,.0f} | {raw[1024]:,.0f} | {roll:,.0f} | {live:.0%} | "
              f"{roll / raw[64]:.2f} | {ship_cells} | {train:,.0f} | {train / raw[64]:.3f} | {cut_roll:,.0f} | "
              f"{cut_roll / raw[64]:.2f} | {cut_train:,.0f} | {cut_train / raw[64]:.3f} |", flush=True)


if __name__ == "__main__":
    main()
