"""The project's tools: the simulator, the experiments, the benchmarks, the loopback launcher.

Every tool is a `tools.X` module, so this package runs first: the numeric settings are taken
here, before any tool imports numpy (smpc_offboard.app.numeric_env: one BLAS thread; with
SMPC_REPRODUCIBLE=1, OpenBLAS's Haswell kernels and numpy's AVX2 code, for exact replays).
"""

from smpc_offboard.app.numeric_env import pin_numerics, reproducible_requested

pin_numerics(reproducible=reproducible_requested())
