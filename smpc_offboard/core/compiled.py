"""The core's compiled kernels (numba), all loaded at once.

A few coarse kernels, each tested against the plain numpy form it computes: the condensed
QP's assembly around DAQP (qp.kernels), the obstacle rows and the reference of each step
(control.rows_kernel, control.reference_kernel), the static tracker's update and the
predictions of every track (tracking.kernels). `warm_up()` loads them from numba's cache
(compiling the ones the cache lacks), so that no control tick waits for the compiler; the
daemon calls it before its READY line. `python -m smpc_offboard.core.compiled` fills the cache
(make install does).
"""

from __future__ import annotations

from smpc_offboard.core.control import reference_kernel, rows_kernel
from smpc_offboard.core.qp import kernels as qp_kernels
from smpc_offboard.core.tracking import kernels as tracker_kernels


def warm_up() -> None:
    qp_kernels.warm_up()
    rows_kernel.warm_up()
    reference_kernel.warm_up()
    tracker_kernels.warm_up()


if __name__ == "__main__":
    warm_up()
    print("smpc_offboard kernels (QP assembly, obstacle rows, reference, tracker): compiled or loaded from the cache")
