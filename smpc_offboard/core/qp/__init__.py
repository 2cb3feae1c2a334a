"""The SMPC's quadratic program in parts: the problem (problem.py, layout.py), and two
formulations with the solver interface each needs: sparse (sparse.py, OSQP / Clarabel) and
condensed (condensed.py, DAQP, the controller's default)."""

from __future__ import annotations

from smpc_offboard.core.qp.condensed import CondensedQp, DaqpBackend, DenseBackend, DenseResult
from smpc_offboard.core.qp.layout import QpLayout, SoftGroup
from smpc_offboard.core.qp.problem import (
    QpBounds,
    QpForm,
    QpSolution,
    QpWeights,
    SmpcProblem,
    command_rows,
    resolve_blocks,
    tilt_polygon_normals,
)
from smpc_offboard.core.qp.sparse import ClarabelBackend, OsqpBackend, SparseBackend, SparseQp


def make_qp(problem: SmpcProblem, backend: SparseBackend | DenseBackend) -> QpForm:
    """The formulation a backend solves: condensed for a dense solver, sparse otherwise."""
    if isinstance(backend, DenseBackend):
        return CondensedQp(problem, backend)
    return SparseQp(problem, backend)


__all__ = ["ClarabelBackend", "CondensedQp", "DaqpBackend", "DenseBackend", "DenseResult", "OsqpBackend",
           "QpBounds", "QpForm", "QpLayout", "QpSolution", "QpWeights", "SmpcProblem", "SoftGroup", "SparseBackend",
           "SparseQp", "command_rows", "make_qp", "resolve_blocks", "tilt_polygon_normals"]
