"""What pinning the floating-point code paths costs and changes (marlrefine.numerics).

Runs the same seeded CACC random campaign (falsification rollouts of the shipped policy) in a
fresh process under three settings, and prints each one's time and how many of its robustness
values differ from the pinned run's, and by how much:

* ``pinned``: marlrefine's default (torch and MKL on their AVX2 paths, numpy without AVX-512);
* ``native``: ``MARLREFINE_NUMERICS=native``, each library picks its kernels by this CPU;
* ``baseline-isa``: torch's scalar kernels and MKL's compatible path
  (``ATEN_CPU_CAPABILITY=default MKL_CBWR=COMPATIBLE``): another machine's rounding, as it were.

On an AVX2 machine ``native`` is ``pinned`` (the same kernels); on an AVX-512 one it is not.

Usage: python benchmarks/numerics.py [--budget 48]
"""

import argparse
import json
import os
import subprocess
import sys
import time

CHILD = r"""
import dataclasses, json, sys, tempfile, time
import torch
from marlrefine.config import load_config
from marlrefine.falsification import falsify_policy
from marlrefine.falsify.store import read_records
from marlrefine.numerics import numerics_report
from marlrefine.rl.checkpoint import load_checkpoint
torch.set_num_threads(1)
cfg = load_config("configs/cacc.toml")
cfg = dataclasses.replace(cfg, falsify=dataclasses.replace(cfg.falsify, method="random", budget=int(sys.argv[1]), batch=8))
policy = load_checkpoint("policies/cacc")[0]
out = tempfile.mkdtemp()
t0 = time.perf_counter()
falsify_policy(cfg, policy, out, [cfg.specs[0].name], progress=False, plots=False)
seconds = time.perf_counter() - t0
rob = [r["robustness"] for r in read_records(f"{out}/falsify/{cfg.specs[0].name}.jsonl")]
print(json.dumps({"seconds": seconds, "robustness": rob, "numerics": numerics_report()}))
"""

SETTINGS = {
    "pinned": {},
    "native": {"MARLREFINE_NUMERICS": "native"},
    "baseline-isa": {"ATEN_CPU_CAPABILITY": "default", "MKL_CBWR": "COMPATIBLE"},
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--budget", type=int, default=48)
    args = ap.parse_args()
    results = {}
    for name, extra in SETTINGS.items():
        env = {k: v for k, v in os.environ.items() if k not in ("MARLREFINE_NUMERICS", "ATEN_CPU_CAPABILITY",
                                                               "MKL_CBWR", "NPY_DISABLE_CPU_FEATURES")}
        t0 = time.perf_counter()
        out = subprocess.run([sys.executable, "-c", CHILD, str(args.budget)], env={**env, **extra},
                             capture_output=True, text=True, check=True)
        results[name] = json.loads(out.stdout.strip().splitlines()[-1])
        results[name]["wall"] = time.perf_counter() - t0
    ref = results["pinned"]["robustness"]
    print("| setting | torch kernels | campaign seconds | seconds / pinned | values differing from pinned | "
          "largest difference |")
    print("|---|---|---|---|---|---|")
    for name, r in results.items():
        diff = [abs(a - b) for a, b in zip(r["robustness"], ref, strict=True)]
        n_diff = sum(d > 0 for d in diff)
        print(f"| {name} | {r['numerics']['torch_cpu_capability']} | {r['seconds']:.1f} | "
              f"{r['seconds'] / results['pinned']['seconds']:.2f} | {n_diff} of {len(ref)} | {max(diff):.2g} |")


if __name__ == "__main__":
    main()
