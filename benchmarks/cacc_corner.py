"""How close CACC's collision corner is to what any controller can avoid (docs/loop.md).

The campaign on a refined CACC policy finds its last collisions at the far corner of the box
(``mid_offset`` → 5, ``mid_speed`` → 1: the middle car starts close behind the front car and
faster). For a grid of starts there, this prints the smallest front–middle gap (m) over the first
``--steps`` steps under the strongest avoidance (front car at full throttle, the others at full
brake, from step 0) and under each given policy (deterministic), and how many grid starts each
policy collides from. A policy whose gap is positive wherever the strongest avoidance leaves
room has fixed the corner; one whose gap reaches 0 only at the box's edge has fixed just the
points it was shown.

Usage: python benchmarks/cacc_corner.py POLICY [POLICY ...] [--rear-offset 0.99 --rear-speed 0.47]
"""

import argparse

import numpy as np
import torch

from marlrefine.envs.cacc import CACC
from marlrefine.rl.checkpoint import load_checkpoint


def deterministic(policy):
    return lambda obs: policy.act(obs, deterministic=True, log_prob=False)[0]


def front_middle_gap(env: CACC, params: np.ndarray, act, steps: int) -> np.ndarray:
    """(n,) the smallest front–middle gap over ``steps`` steps from ``params``, actions by ``act(obs)``."""
    obs = env.reset(seed=[0] * len(params), params=params)
    smallest = np.full(len(params), np.inf)
    for _ in range(steps):
        obs, _, _, _ = env.step(act(obs))
        smallest = np.minimum(smallest, env.signals()["gap"][:, 0, 1])
    return smallest


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("policies", nargs="+")
    ap.add_argument("--rear-offset", type=float, default=0.9867, help="the counterexample of seed 0's π_1")
    ap.add_argument("--rear-speed", type=float, default=0.475)
    ap.add_argument("--steps", type=int, default=40)
    ap.add_argument("--cells", type=int, default=11)
    args = ap.parse_args()
    torch.set_num_threads(1)
    offsets, speeds = np.linspace(4.8, 5.0, args.cells), np.linspace(0.8, 1.0, args.cells)
    params = np.array([[o, args.rear_offset, v, args.rear_speed] for o in offsets for v in speeds])
    env = CACC(len(params))
    low, high = env.action_space.low, env.action_space.high

    def strongest(obs: np.ndarray) -> np.ndarray:
        a = np.zeros((len(params), 3, 2), np.float32)
        a[:, 0, 0], a[:, 1:, 0] = high[0], low[0]
        return a

    rows = {"strongest avoidance": front_middle_gap(env, params, strongest, args.steps)}
    for path in args.policies:
        rows[path] = front_middle_gap(env, params, deterministic(load_checkpoint(path)[0]), args.steps)
    print(f"front–middle gap (m), rows mid_offset {offsets[0]:g}..{offsets[-1]:g}, "
          f"columns mid_speed {speeds[0]:g}..{speeds[-1]:g} (rear_offset {args.rear_offset:g}, "
          f"rear_speed {args.rear_speed:g})")
    np.set_printoptions(precision=3, suppress=True, linewidth=200)
    for name, gap in rows.items():
        grid = gap.reshape(len(offsets), len(speeds))
        print(f"\n{name}: collides from {int((gap <= 0).sum())} of {gap.size}; at the corner {grid[-1, -1]:.4f}, "
              f"smallest {gap.min():.4f}")
        print(grid)


if __name__ == "__main__":
    main()
