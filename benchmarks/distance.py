"""D_v(π_old ‖ π_1) of a finished run at the paper's n (Table 1: n = 1000 nominal starts).

A run's measure phase uses ``[refine] distance_episodes`` nominal starts (300 in the shipped
multiwalker and ant configs, for cost), and changing it would recompute the loop that reads it.
This script measures the same quantity without touching the run, with the measure phase's own
function (``marlrefine.phases.nominal_and_counterexample_distance``: Eq. 7 and its normalised form)
between π_old (the run's ``policies/old``, or its ``[run] policy``, relative to the working
directory) and the first pass's ``policies/safe``, over N nominal starts drawn with ``--seed``
plus the run's counterexamples.
It prints one line per run and writes nothing.

Usage: python benchmarks/distance.py RUN [RUN ...] [--nominal 1000] [--seed 0]
"""

import argparse
import time
from pathlib import Path

from marlrefine.config import load_config
from marlrefine.phases import nominal_and_counterexample_distance
from marlrefine.records import params_array, read_counterexamples
from marlrefine.rl.checkpoint import load_checkpoint


def run_distance(run: Path, nominal: int, seed: int) -> str:
    cfg = load_config(run / "config.toml")
    old = load_checkpoint(run / "policies" / "old" if (run / "policies" / "old").is_dir() else cfg.run.policy)[0]
    new = load_checkpoint(run / "policies" / "safe")[0]
    cex, cex_seeds = params_array(read_counterexamples(run / "counterexamples.json"), cfg.probe_env.param_space.names)
    t0 = time.perf_counter()
    d = nominal_and_counterexample_distance(cfg, old, new, cex, cex_seeds, nominal, seed)
    assert d.normalised is not None
    return (f"{run}: D_v(π_old ‖ π_1) = {d.mean:.3g} ± {d.std:.3g} (Eq. 7), normalised {d.normalised['mean']:.3g} "
            f"± {d.normalised['std']:.3g}; n = {d.n} ({nominal} nominal + {len(cex)} counterexamples); "
            f"{time.perf_counter() - t0:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="finished `marlrefine run` directories")
    parser.add_argument("--nominal", type=int, default=1000, help="nominal starts (default 1000, the paper's n)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the nominal draws")
    args = parser.parse_args()
    if args.nominal < 1:
        parser.error(f"--nominal must be at least 1, got {args.nominal}")
    for run in args.runs:
        for need in ("config.toml", "counterexamples.json", "policies/safe"):
            if not (run / need).exists():
                parser.error(f"'{run}' has no {need}; pass the directory of a finished `marlrefine run`")
        print(run_distance(run, args.nominal, args.seed), flush=True)


if __name__ == "__main__":
    main()
