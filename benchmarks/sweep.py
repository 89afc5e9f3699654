"""A multi-seed falsification sweep, sequential in this process against Ray with N workers.

Both sides run the same ``marlrefine sweep`` (BO, one spec, ``--seeds`` campaigns of ``--budget``
evaluations, batches of 8) on the shipped policy. The local side steps its copies as the config says
(multiwalker: ``n_workers = 2``, both cores); each Ray task runs one campaign in one process, two at
a time. The per-seed stores are compared byte for byte. Then the fixed cost Ray adds per
falsification batch: the same grid-world batch evaluated in this process and by one Ray actor, as
milliseconds per evaluation, and Ray's start-up time and resident memory.

Usage: python benchmarks/sweep.py [--env multiwalker] [--spec fall] [--seeds 10] [--budget 50] [--workers 2]
Needs the ray extra (pip install -e ".[ray]").
"""

import argparse
import dataclasses
import os
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from marlrefine.builders import env_from, specs_from
from marlrefine.config import ParallelConfig, load_config
from marlrefine.experiment import architecture_for, new_networks
from marlrefine.parallel import LocalEvaluator, RayEvaluator, ensure_ray
from marlrefine.sweep import run_sweep


def ray_resident_mb() -> float:
    """Resident memory of Ray's own processes and its workers (from /proc), MB."""
    total = 0
    for pid in os.listdir("/proc"):
        if not pid.isdigit():
            continue
        try:
            cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
            if not any(k in cmd for k in ("raylet", "gcs_server", "ray::", "default_worker.py", "dashboard",
                                         "log_monitor", "runtime_env")):
                continue
            for line in Path(f"/proc/{pid}/status").read_text().splitlines():
                if line.startswith("VmRSS:"):
                    total += int(line.split()[1])
        except (OSError, ValueError):
            continue
    return total / 1024


def per_evaluation_overhead_ms(batch: int = 8, repeats: int = 30) -> tuple[float, float]:
    """(local, ray) milliseconds per evaluation on the same grid-world batch (one actor)."""
    cfg = load_config("configs/gridworld.toml")
    spec = specs_from(cfg)[0]
    policy, _ = new_networks(architecture_for(env_from(cfg, 1), cfg), 0)
    rng = np.random.default_rng(0)
    space = env_from(cfg, 1).param_space
    batches = [(space.sample(batch, rng), rng.integers(0, 2**31 - 1, size=batch)) for _ in range(repeats)]
    local = LocalEvaluator(env_from(cfg, batch), policy, spec)
    remote = RayEvaluator(cfg, policy, spec, batch, workers=1)
    out = []
    for ev in (local, remote):
        ev.evaluate(*batches[0])  # warm up (actor start, first forward)
        t0 = time.perf_counter()
        for p, s in batches:
            ev.evaluate(p, s)
        out.append((time.perf_counter() - t0) / (repeats * batch) * 1e3)
    remote.close()
    return out[0], out[1]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--env", default="multiwalker")
    ap.add_argument("--spec", default="fall")
    ap.add_argument("--config", default="", help="config (default configs/<env>.toml); BENCHMARKS.md's figures "
                                                 "used configs/multiwalker_v0.toml")
    ap.add_argument("--seeds", type=int, default=10)
    ap.add_argument("--budget", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = load_config(args.config or f"configs/{args.env}.toml")
    cfg = dataclasses.replace(cfg, falsify=dataclasses.replace(cfg.falsify, budget=args.budget))
    policy = cfg.run.policy
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        run_sweep(cfg, policy, Path(tmp) / "local", args.seeds, ("bo",), (args.spec,), progress=False)
        local_s = time.perf_counter() - t0

        t0 = time.perf_counter()
        ensure_ray(ParallelConfig("ray", args.workers), num_cpus=args.workers, temp_dir=str(Path(tmp) / "ray_tmp"))
        startup_s = time.perf_counter() - t0
        # each Ray task is one process: no forked env shards inside it
        one = {**cfg.env.options, "n_workers": 1} if "n_workers" in cfg.env.options else cfg.env.options
        ray_cfg = dataclasses.replace(cfg, env=dataclasses.replace(cfg.env, options=one))
        t0 = time.perf_counter()
        run_sweep(ray_cfg, policy, Path(tmp) / "ray", args.seeds, ("bo",), (args.spec,),
                  parallel=ParallelConfig("ray", args.workers), progress=False)
        ray_s = time.perf_counter() - t0
        memory = ray_resident_mb()
        key = f"falsify/bo/{args.spec}"
        same = all((Path(tmp) / "local" / key / f"seed{k}" / "falsify" / f"{args.spec}.jsonl").read_bytes() ==
                   (Path(tmp) / "ray" / key / f"seed{k}" / "falsify" / f"{args.spec}.jsonl").read_bytes()
                   for k in range(args.seeds))
        local_ms, ray_ms = per_evaluation_overhead_ms()
    print(f"{args.env} / {args.spec}: {args.seeds} BO campaigns of {args.budget} evaluations (batch "
          f"{cfg.falsify.batch}), {os.cpu_count()} cores")
    print(f"| sequential local | ray, {args.workers} workers | speed-up | same stores |")
    print("|---|---|---|---|")
    print(f"| {local_s:.1f} s | {ray_s:.1f} s | {local_s / ray_s:.2f} x | {same} |")
    print(f"Ray start-up {startup_s:.1f} s; resident memory of Ray's processes after the sweep {memory:.0f} MB")
    print(f"per evaluation (grid world, batch 8): local {local_ms:.2f} ms, one Ray actor {ray_ms:.2f} ms, "
          f"overhead {ray_ms - local_ms:.2f} ms")


if __name__ == "__main__":
    main()
