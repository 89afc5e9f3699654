"""Train a Stable-Baselines3 PPO on a config's env the PettingZoo way (SuperSuit parameter sharing),
for `marlrefine import sb3` (README walk-through). Any env works, built in or an [env] factory:

    python train_sb3.py spread.toml spread_sb3.zip --steps 100000
    marlrefine import sb3 spread_sb3.zip --config spread.toml --out spread_sb3
"""

import argparse

import supersuit as ss
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.logger import Logger
from stable_baselines3.common.utils import set_random_seed

from marlrefine.builders import env_from
from marlrefine.config import load_config
from marlrefine.envs.pettingzoo import VecEnvParallel

ap = argparse.ArgumentParser()
ap.add_argument("config")
ap.add_argument("model")
ap.add_argument("--steps", type=int, default=100_000)
ap.add_argument("--copies", type=int, default=8)
args = ap.parse_args()
torch.set_num_threads(1)
cfg = load_config(args.config)
parallel = VecEnvParallel(lambda n: env_from(cfg, n))  # one copy as a PettingZoo ParallelEnv
vec = ss.pettingzoo_env_to_vec_env_v1(ss.black_death_v3(parallel))
vec = ss.concat_vec_envs_v1(vec, args.copies, num_cpus=0, base_class="stable_baselines3")
set_random_seed(0)
model = PPO("MlpPolicy", vec, n_steps=cfg.env.options.get("horizon", 128) * 4, batch_size=256, n_epochs=4,
            learning_rate=1e-3, verbose=0, device="cpu", policy_kwargs={"net_arch": [64, 64]})
model.set_logger(Logger(None, []))  # SB3's default logger makes a directory under /tmp per learn()
model.learn(total_timesteps=args.steps)
model.save(args.model)
print(f"saved {args.model}: {model.num_timesteps} agent steps")
