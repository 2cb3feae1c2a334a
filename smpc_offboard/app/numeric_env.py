"""The numeric settings a process takes before it imports numpy (they are read when numpy and
its OpenBLAS load).

- One BLAS thread: the QPs' matrices are small; one thread is faster at the tail and far more
  deterministic for a control loop than threads contending for two cores (tools.bench_solver).
- reproducible (the tools: simulator, experiments, digests): the same bits on any x86-64
  machine with AVX2. Two libraries pick their code by the CPU they run on, and on an AVX-512
  CPU both round differently: OpenBLAS's SkylakeX kernels sum in another order than its
  Haswell ones, and numpy's AVX-512 exp and log are not libm's. Either moves a flight's last
  bits, and soon more. So OpenBLAS is held to its Haswell kernels and numpy to its AVX2 code
  (its AVX-512 groups, by their names in numpy 1.26 to 2.4, switched off). The recorded
  results (docs/results, their digests in docs/results/digests.json) were made that way: on
  2026-12-19 an AVX-512 machine flew 11 of the 12 digested settings differently without it,
  and all 12 as recorded with it. A CPU without AVX2 keeps its own code.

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


def pin_numerics(reproducible: bool = False, cpuinfo: str = "/proc/cpuinfo") -> None:
    """Set the environment of the module docstring; call it before numpy is imported."""
    for var in THREAD_VARS:
        os.environ.setdefault(var, "1")
    if reproducible and has_avx2(cpuinfo):
        os.environ.setdefault("OPENBLAS_CORETYPE", REPRODUCIBLE_BLAS_CORE)
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", " ".join(AVX512_FEATURES))
