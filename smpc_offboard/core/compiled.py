"""The core's compiled kernels (numba), all loaded at once.

`warm_up()` loads every kernel from numba's cache (compiling the ones the cache lacks), so
that no control tick waits for the compiler; the daemon calls it before its READY line.
`python -m smpc_offboard.core.compiled` fills the cache (make install does). No clock here: this
is the core.
"""

from __future__ import annotations

from smpc_offboard.core import chance_kernels, frames, missions_kernels
from smpc_offboard.core.qp import kernels as qp_kernels
from smpc_offboard.core.tracking import kernels as tracker_kernels


def warm_up() -> None:
    qp_kernels.warm_up()
    chance_kernels.warm_up()
    missions_kernels.warm_up()
    frames.warm_up()
    tracker_kernels.warm_up()


if __name__ == "__main__":
    warm_up()
    print("smpc_offboard kernels (QP, chance, mission, tracker, frames): compiled or loaded from the cache")
