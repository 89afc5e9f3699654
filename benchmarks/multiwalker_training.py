"""Multiwalker training throughput: marlrefine MAPPO against Stable-Baselines3 PPO + SuperSuit.

Both sides train a shared 64-64 policy on the same env (PettingZoo SISL multiwalker_v9, 2 walkers,
observation noise off) with the same batch: B parallel copies, n_steps per copy per update,
10 epochs, minibatch 1024 agent samples. SB3 sees the env the way PettingZoo's own SB3 tutorial
builds it: ``pettingzoo_env_to_vec_env_v1`` (one vector slot per agent, parameter sharing) and
``concat_vec_envs_v1`` over B copies in this process (num_cpus=0). Throughput is counted in agent
steps per second (one env step of 2 walkers = 2), collection and updates included; raw random-action
stepping of one PettingZoo env is printed beside them. Our trainer runs twice: collecting whole
episodes in lock-step (a copy whose walkers fell idles until the slowest copy ends) and with refill
(``train.refill``: a finished copy starts its next episode at once, as SB3 resets a slot, while every
episode stays whole for the specs), and with refill and cut (``train.cut``: the episode still
running when a copy has stepped n_steps times is cut there and bootstrapped, SB3's fixed-length
rollouts without the carry-over into the next update). The 2-process columns shard our copies over 2 processes
(``n_workers=2``) against SuperSuit's ``concat_vec_envs_v1(..., num_cpus=2)``. The last line trains
on from the shipped policy, whose episodes all run the horizon, to show the rate without idling.

Usage: python benchmarks/multiwalker_training.py [--envs 16] [--steps 500] [--iterations 3]
Needs the ``bench`` extra (pip install -e ".[bench]").
"""

import argparse
import dataclasses
import time
import warnings

import numpy as np
import torch

from marlrefine.builders import env_from
from marlrefine.config import load_config
from marlrefine.experiment import architecture_for, load_policy, new_networks
from marlrefine.rl.mappo import MAPPOTrainer
from marlrefine.rl.rollout import NominalStarts


def pettingzoo_env(horizon):
    from pettingzoo.sisl import multiwalker_v9
    return multiwalker_v9.parallel_env(n_walkers=2, position_noise=0.0, angle_noise=0.0, max_cycles=horizon,
                                       remove_on_fall=False)


def raw_agent_steps_per_second(horizon: int, seconds: float) -> float:
    env = pettingzoo_env(horizon)
    rng = np.random.default_rng(0)
    steps, t0 = 0, time.perf_counter()
    env.reset(seed=0)
    while time.perf_counter() - t0 < seconds:
        actions = {a: rng.uniform(-1, 1, 4).astype(np.float32) for a in env.agents}
        env.step(actions)
        steps += len(actions)
        if not env.agents:
            env.reset(seed=int(rng.integers(1 << 30)))
    return steps / (time.perf_counter() - t0)


def ours_agent_steps_per_second(B: int, horizon: int, iterations: int, n_workers: int, init: str = "",
                                refill: bool = False, cut: bool = False) -> float:
    cfg = load_config("configs/multiwalker.toml")
    train = dataclasses.replace(cfg.train, num_envs=B, iterations=iterations, rollouts=1, refill=refill, cut=cut)
    env = env_from(cfg, B, n_workers=n_workers)
    env_horizon = env.horizon
    assert env_horizon == horizon, f"configs/multiwalker.toml has horizon {env_horizon}, the benchmark {horizon}"
    policy, critic = new_networks(architecture_for(env, cfg), 0)
    if init:  # a policy that walks: every copy lives the whole horizon, none idles
        policy, critic, _, _ = load_policy(init)
    trainer = MAPPOTrainer(env, policy, critic, train, NominalStarts())
    t0 = time.perf_counter()
    trainer.train(None, progress=False)
    seconds = time.perf_counter() - t0
    env.close()
    return trainer.env_steps * env.n_agents / seconds


def sb3_agent_steps_per_second(B: int, horizon: int, iterations: int, num_cpus: int = 0) -> float:
    import supersuit as ss
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger
    from stable_baselines3.common.utils import set_random_seed

    vec = ss.pettingzoo_env_to_vec_env_v1(pettingzoo_env(horizon))
    vec = ss.concat_vec_envs_v1(vec, B, num_cpus=num_cpus, base_class="stable_baselines3")
    n_steps = horizon  # per vector slot: B x 2 x horizon agent samples per update, as ours collects
    model = PPO("MlpPolicy", vec, n_steps=n_steps, batch_size=1024, n_epochs=10, learning_rate=6e-4,
                clip_range=0.3, gamma=0.99, gae_lambda=0.95, ent_coef=0.0, seed=None, verbose=0,
                policy_kwargs={"net_arch": [64, 64], "activation_fn": torch.nn.ReLU}, device="cpu")
    set_random_seed(0)  # SuperSuit's ConcatVecEnv has no seed(), which PPO(seed=...) would call
    total = iterations * n_steps * vec.num_envs
    model.set_logger(Logger(None, []))  # SB3's default logger makes a directory under /tmp per learn()
    t0 = time.perf_counter()
    model.learn(total_timesteps=total)
    seconds = time.perf_counter() - t0
    vec.close()
    return model.num_timesteps / seconds


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--envs", type=int, default=16)
    ap.add_argument("--steps", type=int, default=500, help="episode horizon = SB3 n_steps")
    ap.add_argument("--iterations", type=int, default=3)
    ap.add_argument("--seconds", type=float, default=5.0)
    ap.add_argument("--init", default="policies/multiwalker_v0", help="a trained policy for the steady-state column")
    args = ap.parse_args()
    torch.set_num_threads(1)
    warnings.filterwarnings("ignore")
    n, it = args.envs, args.iterations
    raw = raw_agent_steps_per_second(args.steps, args.seconds)
    lockstep = ours_agent_steps_per_second(n, args.steps, it, n_workers=1)
    ours = ours_agent_steps_per_second(n, args.steps, it, n_workers=1, refill=True)
    cut = ours_agent_steps_per_second(n, args.steps, it, n_workers=1, refill=True, cut=True)
    sb3 = sb3_agent_steps_per_second(n, args.steps, it)
    ours2 = ours_agent_steps_per_second(n, args.steps, it, n_workers=2, refill=True)
    sb3_2 = sb3_agent_steps_per_second(n, args.steps, it, num_cpus=2)
    steady = ours_agent_steps_per_second(n, args.steps, it, n_workers=1, init=args.init)
    print(f"multiwalker from scratch, B = {n}, {it} updates, agent steps/s (1 torch thread)")
    print("| raw PettingZoo (random actions) | ours, lock-step, 1 process | ours, refill, 1 process "
          "| ours, refill + cut, 1 process | SB3 + SuperSuit, 1 process | refill / SB3 | cut / SB3 | lock-step / SB3 |")
    print("|---|---|---|---|---|---|---|---|")
    print(f"| {raw:,.0f} | {lockstep:,.0f} | {ours:,.0f} | {cut:,.0f} | {sb3:,.0f} | {ours / sb3:.2f} | {cut / sb3:.2f} | "
          f"{lockstep / sb3:.2f} |")
    print("| ours, refill, n_workers=2 | SB3 + SuperSuit, num_cpus=2 | ours / SB3 (2 processes each) |")
    print("|---|---|---|")
    print(f"| {ours2:,.0f} | {sb3_2:,.0f} | {ours2 / sb3_2:.2f} |")
    print(f"marlrefine MAPPO continuing {args.init} (no early falls, so no copy idles), 1 process: "
          f"{steady:,.0f} agent steps/s = {steady / sb3:.2f} x SB3 from scratch")


if __name__ == "__main__":
    main()
