"""Pinned floating-point code paths, so that a seeded run computes the same numbers on another
x86 machine (docs/numerics.md).

torch, MKL and numpy each pick their CPU kernels by the processor's instruction set: the same
seeded CACC campaign rounds differently on an AVX-512 machine than on an AVX2 one, and a
refinement loop amplifies a 1e-7 difference into another outcome. :func:`pin_environment` asks
all three for their AVX2 paths, which every x86-64 machine of the last decade has. It must run
before torch and numpy are imported: ``import marlrefine`` does it first thing, and
:func:`numerics_report` says whether it took effect in this process.

Set ``MARLREFINE_NUMERICS=native`` to let each library pick its fastest kernels instead.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import MutableMapping
from pathlib import Path

# the environment variables pinned, and their value (each only if the user has not set it)
PINNED_ENV = {
    "ATEN_CPU_CAPABILITY": "avx2",  # torch's vectorised kernels: AVX2, also on AVX-512 machines
    "MKL_CBWR": "AVX2",  # MKL's conditional numerical reproducibility: its AVX2 code path
    "NPY_DISABLE_CPU_FEATURES": "X86_V4 AVX512_ICL AVX512_SPR",  # numpy's AVX-512 loops off
}


def cpu_has_avx2(cpuinfo: str | None = None) -> bool:
    """True on an x86-64 Linux machine whose CPU flags list avx2 (False where unknown)."""
    if cpuinfo is None:
        if platform.machine().lower() not in ("x86_64", "amd64"):
            return False
        try:
            cpuinfo = Path("/proc/cpuinfo").read_text()
        except OSError:
            return False
    return any(line.startswith("flags") and " avx2" in line for line in cpuinfo.splitlines())


def pin_environment(environ: MutableMapping[str, str] | None = None, avx2: bool | None = None) -> dict[str, str]:
    """Set :data:`PINNED_ENV` in ``environ`` (``os.environ``) where unset, on an AVX2 machine and
    unless ``MARLREFINE_NUMERICS=native``. Returns what it set."""
    environ = os.environ if environ is None else environ
    if environ.get("MARLREFINE_NUMERICS", "pinned") == "native":
        return {}
    if not (cpu_has_avx2() if avx2 is None else avx2):
        return {}
    set_now = {k: v for k, v in PINNED_ENV.items() if k not in environ}
    environ.update(set_now)
    return set_now


def numerics_report() -> dict[str, object]:
    """What this process computes with: versions, torch's kernel level, MKL's and numpy's
    settings and threads; ``pinned`` says whether every :data:`PINNED_ENV` value is in force.
    Written into each run's metrics.json, so that two machines' results can be compared."""
    import numpy as np
    import torch

    env = {k: os.environ.get(k) for k in (*PINNED_ENV, "MARLREFINE_NUMERICS")}
    capability = torch.backends.cpu.get_cpu_capability()
    numpy_simd = _numpy_simd()
    pinned = (all(env[k] == v for k, v in PINNED_ENV.items()) and capability.lower() == PINNED_ENV["ATEN_CPU_CAPABILITY"]
              and not any(f.startswith(("X86_V4", "AVX512")) for f in numpy_simd))
    return {"pinned": pinned, "machine": platform.machine(), "python": sys.version.split()[0],
            "torch": torch.__version__, "numpy": np.__version__, "torch_cpu_capability": capability,
            "numpy_simd": numpy_simd, "torch_threads": torch.get_num_threads(), "environment": env}


def _numpy_simd() -> list[str]:
    """numpy's dispatched SIMD targets that this process uses (its runtime CPU features)."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:  # another numpy layout: unknown
        return []
    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]
