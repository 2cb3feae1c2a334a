"""The numeric settings a process takes before it imports numpy (read when numpy and its
OpenBLAS load).

- One BLAS thread, always: the QPs' matrices are small; one thread is faster at the tail and
  far more deterministic for a control loop than threads contending for two cores.
- reproducible, an opt-in (`SMPC_REPRODUCIBLE=1` in the environment of a tool): the same bits
  on any x86-64 machine with AVX2, for whoever wants exact replays of a flight across machines
  (tools.digests, a refactoring aid). Two libraries pick their code by the CPU they run on, and
  on an AVX-512 CPU both round differently: OpenBLAS's SkylakeX kernels sum in another order
  than its Haswell ones, and numpy's AVX-512 exp and log are not libm's. The opt-in holds
  OpenBLAS to its Haswell kernels and numpy to its AVX2 code. Nothing else depends on it: the
  results are judged by their intervals over seeds, not by their bits.

A value already in the environment is kept (the user's choice wins). No numpy here.
"""

from __future__ import annotations

import os
import platform

THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
REPRODUCIBLE_BLAS_CORE = "Haswell"
# numpy's AVX-512 dispatch groups: 2.4's names, then those of 1.26-2.3 (unknown names are ignored)
AVX512_FEATURES = ("X86_V4", "AVX512_ICL", "AVX512_SPR", "AVX512F", "AVX512CD", "AVX512_KNL", "AVX512_KNM",
                   "AVX512_SKX", "AVX512_CLX", "AVX512_CNL", "AVX512_FP16")


def has_avx2(cpuinfo: str = "/proc/cpuinfo") -> bool:
    """Whether the CPU has AVX2 (Linux's cpuinfo flags; False where they cannot be read)."""
    if platform.machine().lower() not in ("x86_64", "amd64"):
        return False
    try:
        with open(cpuinfo, encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("flags"):
                    return "avx2" in line.split(":", 1)[1].split()
    except OSError:
        return False
    return False


REPRODUCIBLE_VAR = "SMPC_REPRODUCIBLE"


def reproducible_requested() -> bool:
    return os.environ.get(REPRODUCIBLE_VAR, "") not in ("", "0")


def pin_numerics(reproducible: bool = False, cpuinfo: str = "/proc/cpuinfo") -> None:
    """Set the environment of the module docstring; call it before numpy is imported."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    if reproducible and has_avx2(cpuinfo):
        os.environ.setdefault("OPENBLAS_CORETYPE", REPRODUCIBLE_BLAS_CORE)
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", " ".join(AVX512_FEATURES))
