"""The typed values passed between the parts (design.md, "Contracts").

Arrays are copied, shape-checked and made read-only on construction, so a value seen by the
controller cannot change under it. World ENU / body FLU, SI units; quaternions are (w, x, y, z).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


def frozen_array(value: Any, shape: tuple[int, ...], name: str, *, finite: bool = True) -> FloatArray:
    """A read-only float64 copy of `value` with the given shape (-1: any length)."""
    a = np.array(value, dtype=np.float64)
    got = a.shape
    # (the method forms, not np.all: this runs for every array of every prediction)
    if len(got) != len(shape) or (got != shape and any(s != -1 and s != g for s, g in zip(shape, got))):
        want = "x".join("N" if s == -1 else str(s) for s in shape)
        raise ValueError(f"{name}: expected shape {want}, got {'x'.join(map(str, got))}")
    if finite and not np.isfinite(a).all():
        raise ValueError(f"{name}: non-finite values")
    a.setflags(write=False)
    return a


def _set(obj: object, name: str, value: Any) -> None:
    object.__setattr__(obj, name, value)


class _Rebuilt:
    """Unpickled through the constructor, checks and read-only arrays again.

    Why: pickle's default puts the fields back as they were written, and its arrays come back
    writable. The ROS 2 bridge's process sends its detections this way, and a writable
    position is a numba specialization of its own: the tracker compiled it on the bridge's
    receive thread at the first detection, for seconds on a cold cache, while 385-480 of about
    1,000 detections were pushed out (CI's clean clones, docs/ros2.md). Every field must be
    the constructor's, positional (tests/test_types_wire.py checks).
    """

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return type(self), tuple(getattr(self, f.name) for f in fields(self))  # type: ignore[arg-type]


@dataclass(frozen=True, eq=False)
class VehicleState(_Rebuilt):
    """The vehicle as the controller sees it, world ENU, body FLU."""

    t: float
    pos_enu_m: FloatArray
    vel_enu_m_s: FloatArray
    q_enu_flu: FloatArray
    rates_flu_rad_s: FloatArray = field(default_factory=lambda: np.zeros(3))
    armed: bool = False
    mode: str = "UNKNOWN"
    landed: bool | None = None

    def __post_init__(self) -> None:
        _set(self, "pos_enu_m", frozen_array(self.pos_enu_m, (3,), "pos_enu_m"))
        _set(self, "vel_enu_m_s", frozen_array(self.vel_enu_m_s, (3,), "vel_enu_m_s"))
        q = frozen_array(self.q_enu_flu, (4,), "q_enu_flu")
        n = math.sqrt(float(q @ q))
        if not 0.9 < n < 1.1:
            raise ValueError(f"q_enu_flu: not a unit quaternion (norm {n:.3f})")
        q = q / n  # a new array, finite: frozen here
        q.setflags(write=False)
        _set(self, "q_enu_flu", q)
        _set(self, "rates_flu_rad_s", frozen_array(self.rates_flu_rad_s, (3,), "rates_flu_rad_s"))
        if not math.isfinite(self.t):
            raise ValueError("t: non-finite")


@dataclass(frozen=True, eq=False)
class ObstaclePrediction(_Rebuilt):
    """Where one obstacle will be at each MPC stage k = 1..N: mean and covariance."""

    obstacle_id: str
    radius_m: float
    means_enu_m: FloatArray
    covs_enu_m2: FloatArray
    source: str = "detections"   # or "track": a tracker publisher's (sources.py)
    mode_probabilities: tuple[tuple[str, float], ...] = ()  # the auto tracker's, for the log

    def __post_init__(self) -> None:
        m = frozen_array(self.means_enu_m, (-1, 2), "means_enu_m")
        c = frozen_array(self.covs_enu_m2, (m.shape[0], 2, 2), "covs_enu_m2")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m: must be positive, got {self.radius_m}")
        _set(self, "means_enu_m", m)
        _set(self, "covs_enu_m2", c)

    @property
    def stages(self) -> int:
        return int(self.means_enu_m.shape[0])

    @classmethod
    def many(cls, ids: Sequence[str], radii_m: Sequence[float], means_enu_m: FloatArray, covs_enu_m2: FloatArray,
             sources: Sequence[str], modes: Sequence[tuple[tuple[str, float], ...]]) -> list[ObstaclePrediction]:
        """K predictions from stacked means (K, N, 2) and covariances (K, N, 2, 2), checked as
        the constructor checks each (shapes, finite, positive radii) but once for all: each
        prediction's arrays are read-only views of one read-only copy (a tracker makes K of
        them every tick)."""
        m = frozen_array(means_enu_m, (len(ids), -1, 2), "means_enu_m")
        c = frozen_array(covs_enu_m2, (len(ids), m.shape[1], 2, 2), "covs_enu_m2")
        if not len(radii_m) == len(sources) == len(modes) == len(ids):
            raise ValueError("ids, radii, sources and modes: one each per prediction")
        out = []
        for i, r in enumerate(radii_m):
            if not (math.isfinite(r) and r > 0):
                raise ValueError(f"radius_m: must be positive, got {r}")
            p = object.__new__(cls)  # the fields set as __init__ would, the checks above done for all
            p.__dict__.update(obstacle_id=ids[i], radius_m=r, means_enu_m=m[i], covs_enu_m2=c[i], source=sources[i],
                              mode_probabilities=modes[i])
            out.append(p)
        return out


@dataclass(frozen=True, eq=False)
class Setpoint(_Rebuilt):
    """What goes to the autopilot: attitude of the FLU body in ENU and collective thrust."""

    q_enu_flu: FloatArray
    thrust_n: float
    thrust_normalized: float
    rates_flu_rad_s: FloatArray | None = None

    def __post_init__(self) -> None:
        q = np.array(self.q_enu_flu, dtype=np.float64)
        n = math.sqrt(float(q @ q)) if q.shape == (4,) else 0.0
        if not (math.isfinite(n) and n > 0.0):
            raise ValueError(f"q_enu_flu: expected a finite nonzero 4-vector, got {self.q_enu_flu!r}")
        q /= n
        q.setflags(write=False)
        _set(self, "q_enu_flu", q)
        if not (math.isfinite(self.thrust_n) and math.isfinite(self.thrust_normalized)):
            raise ValueError("thrust: non-finite")
        if not 0.0 <= self.thrust_normalized <= 1.0:
            raise ValueError(f"thrust_normalized: must be in [0, 1], got {self.thrust_normalized}")
        if self.rates_flu_rad_s is not None:
            _set(self, "rates_flu_rad_s", frozen_array(self.rates_flu_rad_s, (3,), "rates"))


@dataclass(frozen=True, eq=False)
class Detection(_Rebuilt):
    """One obstacle detection (schema smpc.obstacle.detection/1), world ENU."""

    obstacle_id: str
    stamp: float
    position_enu_m: FloatArray
    radius_m: float
    measurement_cov_m2: FloatArray | None = None

    def __post_init__(self) -> None:
        _set(self, "position_enu_m", frozen_array(self.position_enu_m, (2,), "position"))
        if self.measurement_cov_m2 is not None:
            _set(self, "measurement_cov_m2",
                 frozen_array(self.measurement_cov_m2, (2, 2), "measurement_covariance"))


TRACK_MODELS = ("static", "constant_velocity", "auto")


@dataclass(frozen=True, eq=False)
class TrackEstimate(_Rebuilt):
    """One obstacle's track at `stamp` (schema smpc.obstacle.track/1), world ENU.

    `position_cov_m2` is the covariance of the obstacle's position, not only of the
    estimate: for the static model it includes the obstacle's random spread around its mean.
    A track with a velocity carries its covariance and the position-velocity cross term
    E[dp dv'] (zero when absent). `last_seen` is the last detection folded in (the stamp
    when not given); a track unobserved past the tracker's grace widens like one of ours.
    """

    obstacle_id: str
    stamp: float
    radius_m: float
    position_enu_m: FloatArray
    position_cov_m2: FloatArray
    model: str = "static"
    velocity_enu_m_s: FloatArray | None = None
    velocity_cov_m2_s2: FloatArray | None = None
    position_velocity_cov_m2_s: FloatArray | None = None
    mode_probabilities: tuple[tuple[str, float], ...] = ()
    last_seen: float | None = None

    def __post_init__(self) -> None:
        _set(self, "position_enu_m", frozen_array(self.position_enu_m, (2,), "position"))
        _set(self, "position_cov_m2", frozen_array(self.position_cov_m2, (2, 2), "position_covariance"))
        if self.model not in TRACK_MODELS:
            raise ValueError(f"model: one of {TRACK_MODELS}, got {self.model!r}")
        if not (math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError(f"radius_m: must be positive, got {self.radius_m}")
        if not math.isfinite(self.stamp):
            raise ValueError("stamp: non-finite")
        if self.velocity_enu_m_s is None:
            if self.velocity_cov_m2_s2 is not None or self.position_velocity_cov_m2_s is not None:
                raise ValueError("velocity covariance without a velocity")
        else:
            _set(self, "velocity_enu_m_s", frozen_array(self.velocity_enu_m_s, (2,), "velocity"))
            vc = np.zeros((2, 2)) if self.velocity_cov_m2_s2 is None else self.velocity_cov_m2_s2
            xc = np.zeros((2, 2)) if self.position_velocity_cov_m2_s is None else self.position_velocity_cov_m2_s
            _set(self, "velocity_cov_m2_s2", frozen_array(vc, (2, 2), "velocity_covariance"))
            _set(self, "position_velocity_cov_m2_s", frozen_array(xc, (2, 2), "position_velocity_covariance"))
        if self.last_seen is None:
            _set(self, "last_seen", self.stamp)

    @property
    def seen(self) -> float:
        return float(self.stamp if self.last_seen is None else self.last_seen)

    def joint_cov(self) -> FloatArray:
        """The 4x4 covariance of [x, y, vx, vy] (velocity blocks zero without a velocity)."""
        c = np.zeros((4, 4))
        c[:2, :2] = self.position_cov_m2
        if self.velocity_enu_m_s is not None:
            assert self.velocity_cov_m2_s2 is not None and self.position_velocity_cov_m2_s is not None
            c[2:, 2:] = self.velocity_cov_m2_s2
            c[:2, 2:] = self.position_velocity_cov_m2_s
            c[2:, :2] = self.position_velocity_cov_m2_s.T
        return c


VEHICLE_PHASES = ("flying", "holding", "landing", "failsafe")


@dataclass(frozen=True, eq=False)
class VehiclePlan(_Rebuilt):
    """Another vehicle's plan (schema smpc.vehicle.plan/2), world ENU: where it means to be at
    each stage of its horizon, how sure it is of that (the covariance of its own tracking error
    at that stage, its placement's included), its size, what it is doing and its priority."""

    vehicle_id: str
    stamp: float                 # the sender's wall clock when it solved the plan
    times_s: FloatArray          # (N+1,) stage times after the stamp, from 0, increasing
    positions_enu_m: FloatArray  # (N+1, 3)
    covs_enu_m2: FloatArray      # (N+1, 2, 2) horizontal, symmetric positive semi-definite
    radius_m: float
    phase: str = "flying"
    priority: int = 0

    def __post_init__(self) -> None:
        t = frozen_array(self.times_s, (-1,), "times")
        if len(t) < 2 or t[0] != 0.0 or not np.all(np.diff(t) > 0.0):
            raise ValueError("times: two or more, from 0, increasing")
        _set(self, "times_s", t)
        _set(self, "positions_enu_m", frozen_array(self.positions_enu_m, (len(t), 3), "positions"))
        c = frozen_array(self.covs_enu_m2, (len(t), 2, 2), "covariances")
        if not np.allclose(c, np.swapaxes(c, 1, 2), atol=1e-9) or np.min(np.linalg.eigvalsh(c)) < -1e-9:
            raise ValueError("covariances: not symmetric positive semi-definite")
        _set(self, "covs_enu_m2", c)
        if not (self.vehicle_id and math.isfinite(self.stamp) and math.isfinite(self.radius_m) and self.radius_m > 0):
            raise ValueError("vehicle_id, a finite stamp and a positive radius are required")
        if self.phase not in VEHICLE_PHASES:
            raise ValueError(f"phase: one of {VEHICLE_PHASES}, got {self.phase!r}")
