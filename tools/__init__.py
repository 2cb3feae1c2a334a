"""The project's tools: the simulator, the experiments, the benchmarks, the loopback launcher.

Every tool is a `tools.X` module, so this package runs first: the numeric settings are taken
here, before any tool imports numpy (smpc_offboard.app.numeric_env: one BLAS thread, OpenBLAS's
Haswell kernels and numpy's AVX2 code, with which the recorded results replay bit for bit).
"""

from smpc_offboard.app.numeric_env import pin_numerics

pin_numerics(reproducible=True)
