"""`python -m smpc_offboard.qp`: compile the condensed QP's kernels into numba's cache (make
install does), so that no process waits for the compiler at its first step. (No clock here:
the qp package is the core's.)"""

from .kernels import warm_up

warm_up()
print("smpc_offboard.qp kernels: compiled, or loaded from numba's cache")
