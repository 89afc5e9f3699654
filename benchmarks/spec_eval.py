"""Spec robustness: marlrefine (numpy, vectorised) against rtamt (the oracle).

The same N traces x T steps through both; prints both times, the speed-up
and the max abs difference.  Usage: python benchmarks/spec_eval.py [--traces 1000] [--steps 500]
"""

import argparse
import time

import numpy as np
import rtamt

from marlrefine.specs import Spec

OURS = "always(implies(gap > 0, speed > 0.5) and abs(x - y) < 3) and always[10:400](x + 2 * y >= -4)"
RTAMT = "always(((gap > 0) -> (speed > 0.5)) and (abs(x - y) < 3)) and always[10:400](x + 2 * y >= (0.0 - 4.0))"
NAMES = ("gap", "speed", "x", "y")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--traces", type=int, default=1000)
    ap.add_argument("--steps", type=int, default=500)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    B, T = args.traces, args.steps
    signals = {n: np.cumsum(rng.normal(scale=0.2, size=(B, T)), axis=1) + rng.normal(size=(B, 1)) for n in NAMES}

    spec = Spec("bench", "global", OURS)
    t0 = time.perf_counter()
    ours = spec.robustness(signals)
    t_first = time.perf_counter() - t0
    repeats = []
    for _ in range(5):  # steady state: best of 5 (timeit's convention)
        t0 = time.perf_counter()
        spec.robustness(signals)
        repeats.append(time.perf_counter() - t0)
    t_ours = min(repeats)

    monitor = rtamt.StlDiscreteTimeSpecification()
    for n in NAMES:
        monitor.declare_var(n, "float")
    monitor.spec = RTAMT
    monitor.parse()
    theirs = np.empty(B)
    t0 = time.perf_counter()
    for b in range(B):
        data = {"time": list(range(T)), **{n: signals[n][b].tolist() for n in NAMES}}
        theirs[b] = monitor.evaluate(data)[0][1]
    t_rtamt = time.perf_counter() - t0

    print(f"traces x steps      : {B} x {T}")
    print(f"marlrefine (numpy)  : {t_ours:.4f} s best of 5 ({t_first:.4f} s first call, cold memory)")
    print(f"rtamt (offline, DT) : {t_rtamt:.2f} s")
    print(f"speed-up            : {t_rtamt / t_ours:.0f}x  ({t_rtamt / t_first:.0f}x against the first call)")
    print(f"max |difference|    : {np.abs(ours - theirs).max():.3e}")


if __name__ == "__main__":
    main()
