"""Where every quantity sits in the SMPC's QP: the augmented state, the soft bounds, the
decision vector. One object, so that adding a state or a bound is one change here and the
sparse rows and the condensed slack columns follow from it.

The augmented state is z = [x; i]: the model state x (model.StateLayout) and the integral of
the position error i (3). The sparse decision vector is
    [z_0 .. z_N | u_0 .. u_{N-1} | sigma_1 .. sigma_M | eps_1 .. eps_G]
with sigma one slack per obstacle slot (its largest violation over the horizon) and eps one
slack per soft-bound group (below).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.core.model import StateLayout

I64 = NDArray[np.int64]


@dataclass(frozen=True)
class SoftGroup:
    """States bounded softly, sharing one slack (exact L1 penalty rho_soft)."""

    name: str
    states: slice            # in the model state
    row_margin: float        # condensed solve: a row this near its bound is in the first guess


def soft_groups(states: StateLayout) -> tuple[SoftGroup, ...]:
    """The soft-bound groups: environment box and floor, speed, tilt (both models)."""
    return (SoftGroup("position", states.pos, 0.3),        # m
            SoftGroup("velocity", states.vel, 0.3),        # m/s
            SoftGroup("tilt", states.tilt, 0.05))          # rad


@dataclass(frozen=True)
class QpLayout:
    states: StateLayout
    nu: int
    n_stages: int
    n_obstacles: int

    @cached_property
    def nx(self) -> int:
        return self.states.nx

    @cached_property
    def nz(self) -> int:
        """Augmented state: model state and the three position-error integrators."""
        return self.states.nx + 3

    @cached_property
    def integral(self) -> slice:
        return slice(self.states.nx, self.states.nx + 3)

    @cached_property
    def horizontal_pairs(self) -> tuple[int, ...]:
        """First index of each (east, north) pair that a yaw turns: position, velocity, integral."""
        return (self.states.pos.start, self.states.vel.start, self.states.nx)

    # --- soft bounds ----------------------------------------------------------------------
    @cached_property
    def soft(self) -> tuple[SoftGroup, ...]:
        return soft_groups(self.states)

    @cached_property
    def soft_states(self) -> I64:
        """Model-state index of each soft-bounded column, group after group."""
        return np.concatenate([np.arange(g.states.start, g.states.stop) for g in self.soft])

    @cached_property
    def n_soft(self) -> int:
        """Soft-bounded states per stage (the width of set_soft_bounds' arrays)."""
        return len(self.soft_states)

    @cached_property
    def n_soft_groups(self) -> int:
        return len(self.soft)

    @cached_property
    def soft_group_of(self) -> I64:
        """Group (slack) of each soft-bounded column."""
        return np.repeat(np.arange(self.n_soft_groups), [g.states.stop - g.states.start for g in self.soft])

    @cached_property
    def soft_margin(self) -> NDArray[np.float64]:
        return np.array([self.soft[g].row_margin for g in self.soft_group_of])

    def soft_group_index(self, name: str) -> int:
        """The slack (group) number of a soft-bound group, by name."""
        return [g.name for g in self.soft].index(name)

    def soft_column_of(self, states: slice) -> slice:
        """Columns of the soft bounds that bound these (soft-bounded, contiguous) model states."""
        cols = [int(np.flatnonzero(self.soft_states == i)[0]) for i in range(states.start, states.stop)]
        if cols != list(range(cols[0], cols[0] + len(cols))):
            raise ValueError(f"states {states} are not contiguous in the soft bounds")
        return slice(cols[0], cols[0] + len(cols))

    def soft_columns(self, **values: float | tuple[float, ...] | NDArray[np.float64]) -> NDArray[np.float64]:
        """A row over the soft-bounded columns from per-group values, by group name."""
        unknown = set(values) - {g.name for g in self.soft}
        if unknown or len(values) != self.n_soft_groups:
            raise ValueError(f"soft groups are {[g.name for g in self.soft]}, got {sorted(values)}")
        return np.concatenate([np.broadcast_to(np.asarray(values[g.name], float), (g.states.stop - g.states.start,))
                               for g in self.soft])

    # --- the sparse decision vector -------------------------------------------------------
    @cached_property
    def u0(self) -> int:
        return (self.n_stages + 1) * self.nz

    @cached_property
    def sigma0(self) -> int:
        return self.u0 + self.n_stages * self.nu

    @cached_property
    def eps0(self) -> int:
        return self.sigma0 + self.n_obstacles

    @cached_property
    def n_var(self) -> int:
        return self.eps0 + self.n_soft_groups

    def z(self, k: int, j: int | I64 = 0) -> I64:
        """Index of state j of stage k."""
        return np.asarray(k * self.nz + np.asarray(j), dtype=np.int64)

    def u(self, k: int, j: int | I64 = 0) -> I64:
        """Index of input j of stage k."""
        return np.asarray(self.u0 + k * self.nu + np.asarray(j), dtype=np.int64)
