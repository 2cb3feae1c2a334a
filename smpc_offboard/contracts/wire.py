"""Zenoh payloads: one JSON object each, with a versioned `schema` and a `stamp`.

Decoding validates everything (design.md, "Wire formats"): anything malformed raises
WireError with a short `cause`, which the feed counts; nothing invalid reaches the tracker.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np

from smpc_offboard.contracts import geodesy
from smpc_offboard.contracts.tomlconf import spec
from smpc_offboard.contracts.types import TRACK_MODELS, VEHICLE_PHASES, Detection, TrackEstimate, VehiclePlan

DETECTION = "smpc.obstacle.detection/1"
TRACK = "smpc.obstacle.track/1"
TRUTH = "smpc.obstacle.truth/1"
VEHICLE_STATE = "smpc.vehicle.state/1"
PLAN = "smpc.vehicle.plan/2"
TRACKS = "smpc.vehicle.tracks/1"
ENCODING = "application/json"
MAX_PAYLOAD_BYTES = 65536
MAX_PLAN_STAGES = 1000   # the decode's bound (the plausibility's max_plan_stages is tighter)


T = TypeVar("T")


class WireError(ValueError):
    """A payload that does not decode. `cause` is one of CAUSES."""

    CAUSES = (
        "too_large", "parse", "not_object", "schema", "frame", "shape_kind", "missing_field",
        "type", "non_finite", "radius", "covariance", "id", "stamp", "position", "implausible", "plan",
    )

    def __init__(self, cause: str, detail: str) -> None:
        assert cause in self.CAUSES, cause
        self.cause = cause
        super().__init__(f"{cause}: {detail}")


def decoded(decode: Callable[[], T], reject: Callable[[str, str], None]) -> T | None:
    """decode()'s result, or None with the rejection said to reject(cause, text): a WireError by
    its cause, anything else a payload provokes as "parse" (a feed counts it, never raises it
    into its transport's thread)."""
    try:
        return decode()
    except WireError as e:
        reject(e.cause, str(e))
    except Exception as e:  # noqa: BLE001 (whatever a hostile payload provokes)
        reject("parse", f"{type(e).__name__}: {e}")
    return None


def _obj(payload: bytes | str) -> dict[str, Any]:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise WireError("too_large", f"{len(payload)} bytes")
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError, RecursionError, OverflowError) as e:
        # RecursionError: nesting deeper than the interpreter's stack; OverflowError: a number
        # the float type cannot hold, where JSON allows any
        raise WireError("parse", f"{type(e).__name__}: {str(e)[:80]}") from None
    if not isinstance(obj, dict):
        raise WireError("not_object", type(obj).__name__)
    return obj


def _num(obj: dict[str, Any], key: str) -> float:
    if key not in obj:
        raise WireError("missing_field", key)
    v = obj[key]
    if isinstance(v, bool) or not isinstance(v, int | float):
        raise WireError("type", f"{key} must be a number")
    try:
        f = float(v)
    except OverflowError:  # an integer past the float range (JSON has no bound on digits)
        raise WireError("non_finite", key) from None
    if not math.isfinite(f):
        raise WireError("non_finite", key)
    return f


def _vec(obj: dict[str, Any], key: str, n: int) -> np.ndarray:
    if key not in obj:
        raise WireError("missing_field", key)
    v = obj[key]
    if not isinstance(v, list) or len(v) != n:
        raise WireError("type", f"{key} must be an array of {n} numbers")
    out = []
    for x in v:
        if isinstance(x, bool) or not isinstance(x, int | float):
            raise WireError("type", f"{key} must hold numbers")
        try:
            f = float(x)
        except OverflowError:
            raise WireError("non_finite", key) from None
        if not math.isfinite(f):
            raise WireError("non_finite", key)
        out.append(f)
    return np.array(out)


def _mat2(obj: dict[str, Any], key: str) -> np.ndarray:
    v = obj[key]
    if not isinstance(v, list) or len(v) != 2:
        raise WireError("type", f"{key} must be a 2x2 array")
    rows = [_vec({"r": r}, "r", 2) for r in v]
    return np.array(rows)


def check_covariance(c: np.ndarray, what: str = "covariance") -> None:
    """Symmetric positive semi-definite, or WireError('covariance')."""
    if not np.all(np.isfinite(c)):
        raise WireError("non_finite", what)
    scale = max(1.0, float(np.max(np.abs(c))))
    if float(np.max(np.abs(c - c.T))) > 1e-9 * scale:
        raise WireError("covariance", f"{what} not symmetric")
    if float(np.min(np.linalg.eigvalsh(c))) < -1e-12 * scale:
        raise WireError("covariance", f"{what} not positive semi-definite")


def _schema(obj: dict[str, Any], want: str) -> None:
    s = obj.get("schema")
    if s != want:
        raise WireError("schema", f"expected {want}, got {str(s)[:60]!r}")


def _id(obj: dict[str, Any]) -> str:
    i = obj.get("id")
    if not isinstance(i, str) or not (0 < len(i) <= 64) or any(c in i for c in "/*$# "):
        raise WireError("id", f"bad id {str(i)[:40]!r}")
    return i


FRAMES = ("world_enu", "wgs84")  # position [x, y] m in the world, or [lat deg, lon deg]


def encode_detection(d: Detection, frame: str = "world_enu",
                     anchor_lla: Sequence[float] | None = None) -> bytes:
    """frame "wgs84" writes the position as [lat deg, lon deg] (needs the world's anchor);
    the covariance stays in m^2 along east and north."""
    if frame == "wgs84":
        if anchor_lla is None:
            raise ValueError("a wgs84 detection needs the world's geodetic anchor")
        lat, lon, _ = geodesy.world_enu_to_lla([*d.position_enu_m, 0.0], anchor_lla)
        position = [lat, lon]
    elif frame == "world_enu":
        position = [float(x) for x in d.position_enu_m]
    else:
        raise ValueError(f"frame must be one of {FRAMES}, got {frame!r}")
    msg: dict[str, Any] = {
        "schema": DETECTION, "id": d.obstacle_id, "stamp": d.stamp, "frame": frame,
        "shape": "cylinder", "position": position, "radius": float(d.radius_m),
    }
    if d.measurement_cov_m2 is not None:
        msg["measurement_covariance"] = np.asarray(d.measurement_cov_m2).tolist()
    return json.dumps(msg, separators=(",", ":")).encode()


def _header(payload: bytes | str, schema: str) -> tuple[dict[str, Any], str, float]:
    """The object, its id and its stamp, for either obstacle payload (detection, track)."""
    obj = _obj(payload)
    _schema(obj, schema)
    oid = _id(obj)
    stamp = _num(obj, "stamp")
    if stamp <= 0:
        raise WireError("stamp", f"{stamp}")
    return obj, oid, stamp


def decode_detection(payload: bytes | str, anchor_lla: Sequence[float] | None = None) -> Detection:
    """A detection in world ENU; a "wgs84" one is placed with the world's anchor (rejected
    without one)."""
    obj, oid, stamp = _header(payload, DETECTION)
    frame = obj.get("frame")
    if frame not in FRAMES:
        raise WireError("frame", f"{str(frame)[:40]!r}")
    if obj.get("shape") != "cylinder":
        raise WireError("shape_kind", f"{str(obj.get('shape'))[:40]!r}")
    pos = _vec(obj, "position", 2)
    if frame == "wgs84":
        if anchor_lla is None:
            raise WireError("frame", "a wgs84 detection, and the world has no geodetic anchor")
        if not (-90.0 <= pos[0] <= 90.0 and -180.0 <= pos[1] <= 180.0):
            raise WireError("position", f"[{pos[0]}, {pos[1]}] is not [lat deg, lon deg]")
        pos = geodesy.lla_to_world_enu([pos[0], pos[1], anchor_lla[2]], anchor_lla)[:2]
    radius = _num(obj, "radius")
    if radius <= 0:
        raise WireError("radius", f"{radius}")
    cov = None
    if obj.get("measurement_covariance") is not None:
        cov = _mat2(obj, "measurement_covariance")
        check_covariance(cov, "measurement_covariance")
    return Detection(oid, stamp, pos, radius, cov)


def encode_track(e: TrackEstimate) -> bytes:
    """A track (world ENU): position, its covariance; velocity, its covariance and the
    position-velocity cross covariance where the model has a velocity; the model and its
    mode probabilities (auto)."""
    msg: dict[str, Any] = {
        "schema": TRACK, "id": e.obstacle_id, "stamp": e.stamp, "frame": "world_enu", "shape": "cylinder",
        "radius": float(e.radius_m), "model": e.model, "position": [float(x) for x in e.position_enu_m],
        "position_covariance": np.asarray(e.position_cov_m2).tolist(), "last_seen": e.seen,
    }
    if e.velocity_enu_m_s is not None:
        msg["velocity"] = [float(x) for x in e.velocity_enu_m_s]
        msg["velocity_covariance"] = np.asarray(e.velocity_cov_m2_s2).tolist()
        msg["position_velocity_covariance"] = np.asarray(e.position_velocity_cov_m2_s).tolist()
    if e.mode_probabilities:
        msg["mode_probabilities"] = dict(e.mode_probabilities)
    return json.dumps(msg, separators=(",", ":")).encode()


def decode_track(payload: bytes | str) -> TrackEstimate:
    """A track, validated like a detection; the joint [position, velocity] covariance must
    be symmetric positive semi-definite, mode probabilities in [0, 1] summing to 1."""
    obj, oid, stamp = _header(payload, TRACK)
    last_seen = _num(obj, "last_seen") if "last_seen" in obj else stamp
    if not 0 < last_seen <= stamp + 1e-6:
        raise WireError("stamp", f"last_seen {last_seen} after the stamp {stamp}")
    if obj.get("frame") != "world_enu":
        raise WireError("frame", f"{str(obj.get('frame'))[:40]!r} (tracks are world_enu)")
    if obj.get("shape") != "cylinder":
        raise WireError("shape_kind", f"{str(obj.get('shape'))[:40]!r}")
    model = obj.get("model")
    if model not in TRACK_MODELS:
        raise WireError("type", f"model must be one of {TRACK_MODELS}, got {str(model)[:40]!r}")
    radius = _num(obj, "radius")
    if radius <= 0:
        raise WireError("radius", f"{radius}")
    pos = _vec(obj, "position", 2)
    if "position_covariance" not in obj:
        raise WireError("missing_field", "position_covariance")
    pc = _mat2(obj, "position_covariance")
    vel = vc = xc = None
    joint = pc
    if obj.get("velocity") is not None:
        vel = _vec(obj, "velocity", 2)
        for k in ("velocity_covariance", "position_velocity_covariance"):
            if k not in obj:
                raise WireError("missing_field", k)
        vc, xc = _mat2(obj, "velocity_covariance"), _mat2(obj, "position_velocity_covariance")
        joint = np.block([[pc, xc], [xc.T, vc]])
    elif model != "static":
        raise WireError("missing_field", f"velocity (model {model})")
    check_covariance(joint, "track covariance")
    modes: tuple[tuple[str, float], ...] = ()
    mp = obj.get("mode_probabilities")
    if mp is not None:
        if not isinstance(mp, dict) or not mp or any(k not in TRACK_MODELS[:2] for k in mp):
            raise WireError("type", "mode_probabilities: an object of static / constant_velocity")
        modes = tuple((k, _num(mp, k)) for k in TRACK_MODELS[:2] if k in mp)
        if any(not 0.0 <= p <= 1.0 for _, p in modes) or abs(sum(p for _, p in modes) - 1.0) > 1e-3:
            raise WireError("type", "mode_probabilities must be in [0, 1] and sum to 1")
    return TrackEstimate(oid, stamp, radius, pos, pc, model=str(model), velocity_enu_m_s=vel, velocity_cov_m2_s2=vc,
                         position_velocity_cov_m2_s=xc, mode_probabilities=modes, last_seen=last_seen)


@dataclass(frozen=True)
class Plausibility:
    """What a detection, a track or another vehicle's plan may claim and still steer the
    vehicle (the feeds' checks, after the decode's): a larger radius, a wider covariance (m^2,
    or m^2/s^2 for a track's velocity), a faster track or plan, a stamp from the future, a
    position far outside the world, a plan of too many stages or too long: rejected as
    `implausible` (or `stamp`) and counted."""

    max_radius_m: float = spec(50.0, gt=0.0, doc="larger obstacles are not an obstacle detector's")
    max_covariance_m2: float = spec(100.0, gt=0.0, doc="largest eigenvalue of a detection's (or a plan stage's) "
                                                       "covariance")
    max_future_s: float = spec(0.5, ge=0.0, doc="a stamp this far ahead of our clock is refused (clock skew)")
    max_past_s: float = spec(
        30.0, gt=0.0, doc="a detection, or a track last observed, this long before our clock is refused")
    box_margin_m: float = spec(50.0, ge=0.0, doc="positions this far outside the environment box are refused")
    max_speed_m_s: float = spec(20.0, gt=0.0, doc="a track's velocity, a plan's speed between stages, at most (m/s)")
    max_vehicle_radius_m: float = spec(10.0, gt=0.0, doc="another vehicle's radius at most (m)")
    max_plan_stages: int = spec(200, ge=2, doc="a plan's stages at most (N+1)")
    max_plan_span_s: float = spec(60.0, gt=0.0, doc="a plan's last stage at most this long after its stamp")
    max_plan_past_s: float = spec(5.0, gt=0.0, doc="a plan this long before our clock is refused (one that old is "
                                                   "dropped anyway: fleet.neighbours.timeout_s)")


def _check_covs(covs: Sequence[np.ndarray | None], limits: Plausibility) -> None:
    for c in covs:
        if c is not None:
            big = float(np.max(np.linalg.eigvalsh(np.asarray(c))))
            if big > limits.max_covariance_m2:
                raise WireError("implausible", f"covariance {big:.3g} > {limits.max_covariance_m2:g}")


def _check_stamp(stamp: float, seen: float, max_past_s: float, limits: Plausibility, now_wall: float) -> None:
    if stamp > now_wall + limits.max_future_s:
        raise WireError("stamp", f"{stamp - now_wall:.3g} s in the future")
    if seen < now_wall - max_past_s:
        raise WireError("stamp", f"observed {now_wall - seen:.3g} s ago")


def _check_box(xy: np.ndarray, limits: Plausibility, box: tuple[Sequence[float], Sequence[float]] | None) -> None:
    """Every row of xy (K, 2) inside the box and its margin."""
    if box is None:
        return
    lo, hi, m = box[0], box[1], limits.box_margin_m
    out = ((xy[:, 0] < lo[0] - m) | (xy[:, 0] > hi[0] + m) | (xy[:, 1] < lo[1] - m) | (xy[:, 1] > hi[1] + m))
    if out.any():
        x, y = (float(v) for v in xy[int(np.argmax(out))])
        raise WireError("implausible", f"position ({x:.1f}, {y:.1f}) more than {m:g} m outside the world")


def check_plausible(d: Detection | TrackEstimate | VehiclePlan, limits: Plausibility, now_wall: float,
                    box: tuple[Sequence[float], Sequence[float]] | None = None) -> None:
    """WireError('implausible' | 'stamp') for a well-formed detection, track or plan that
    cannot be true: the same rules for all (radius, covariances, stamps, the box), and for a
    track its velocity's speed, for a plan its speed between stages, its stages and its span."""
    if isinstance(d, VehiclePlan):
        _check_plan(d, limits, now_wall, box)
        return
    if d.radius_m > limits.max_radius_m:
        raise WireError("implausible", f"radius {d.radius_m:g} m > {limits.max_radius_m:g}")
    _check_covs([d.measurement_cov_m2] if isinstance(d, Detection) else [d.position_cov_m2, d.velocity_cov_m2_s2],
                limits)
    if isinstance(d, TrackEstimate) and d.velocity_enu_m_s is not None:
        speed = float(np.hypot(*d.velocity_enu_m_s))
        if speed > limits.max_speed_m_s:
            raise WireError("implausible", f"speed {speed:.3g} m/s > {limits.max_speed_m_s:g}")
    _check_stamp(d.stamp, d.stamp if isinstance(d, Detection) else d.seen, limits.max_past_s, limits, now_wall)
    _check_box(np.asarray(d.position_enu_m, float)[None, :2], limits, box)


def _check_plan(p: VehiclePlan, limits: Plausibility, now_wall: float,
                box: tuple[Sequence[float], Sequence[float]] | None) -> None:
    """A plan cannot take a flight: bounded radius, stages, span, speeds and covariances."""
    if p.radius_m > limits.max_vehicle_radius_m:
        raise WireError("implausible", f"vehicle radius {p.radius_m:g} m > {limits.max_vehicle_radius_m:g}")
    n = len(p.times_s)
    if n > limits.max_plan_stages:
        raise WireError("implausible", f"{n} stages > {limits.max_plan_stages}")
    if p.times_s[-1] > limits.max_plan_span_s:
        raise WireError("implausible", f"plan spans {p.times_s[-1]:.3g} s > {limits.max_plan_span_s:g}")
    step = np.linalg.norm(np.diff(p.positions_enu_m, axis=0), axis=1) / np.diff(p.times_s)
    if float(step.max()) > limits.max_speed_m_s:
        raise WireError("implausible", f"speed {float(step.max()):.3g} m/s between stages > {limits.max_speed_m_s:g}")
    big = float(np.max(np.linalg.eigvalsh(p.covs_enu_m2)))
    if big > limits.max_covariance_m2:
        raise WireError("implausible", f"covariance {big:.3g} > {limits.max_covariance_m2:g}")
    _check_stamp(p.stamp, p.stamp, limits.max_plan_past_s, limits, now_wall)
    _check_box(p.positions_enu_m[:, :2], limits, box)


@dataclass(frozen=True)
class Truth:
    obstacle_id: str
    stamp: float
    position_enu_m: tuple[float, float]
    radius_m: float
    velocity_enu_m_s: tuple[float, float]


def encode_truth(t: Truth) -> bytes:
    return json.dumps({
        "schema": TRUTH, "id": t.obstacle_id, "stamp": t.stamp,
        "position": list(t.position_enu_m), "radius": t.radius_m,
        "velocity": list(t.velocity_enu_m_s),
    }, separators=(",", ":")).encode()


def decode_truth(payload: bytes | str) -> Truth:
    obj = _obj(payload)
    _schema(obj, TRUTH)
    oid = _id(obj)
    p = _vec(obj, "position", 2)
    v = _vec(obj, "velocity", 2)
    r = _num(obj, "radius")
    if r <= 0:
        raise WireError("radius", f"{r}")
    return Truth(oid, _num(obj, "stamp"), (p[0], p[1]), r, (v[0], v[1]))


def encode_vehicle_state(stamp: float, pos_enu_m: Sequence[float] | np.ndarray,
                         vel_enu_m_s: Sequence[float] | np.ndarray,
                         mode: str, armed: bool) -> bytes:
    return json.dumps({
        "schema": VEHICLE_STATE, "stamp": stamp, "position": [float(x) for x in pos_enu_m],
        "velocity": [float(x) for x in vel_enu_m_s], "mode": mode, "armed": bool(armed),
    }, separators=(",", ":")).encode()


def decode_vehicle_state(payload: bytes | str) -> dict[str, Any]:
    obj = _obj(payload)
    _schema(obj, VEHICLE_STATE)
    _num(obj, "stamp")
    _vec(obj, "position", 3)
    _vec(obj, "velocity", 3)
    if not isinstance(obj.get("mode"), str) or not isinstance(obj.get("armed"), bool):
        raise WireError("type", "mode must be a string and armed a boolean")
    return obj


def encode_plan(p: VehiclePlan) -> bytes:
    """Another vehicle's plan (smpc.vehicle.plan/2, world ENU): its stage times from the stamp,
    positions (0.1 mm), horizontal covariances per stage (exact: a rounded one may not stay
    positive semi-definite), radius, phase and priority."""
    return json.dumps({
        "schema": PLAN, "id": p.vehicle_id, "stamp": p.stamp, "frame": "world_enu",
        "times": [round(float(x), 6) for x in p.times_s],
        "positions": np.round(p.positions_enu_m, 4).tolist(),
        "covariances": p.covs_enu_m2.tolist(),
        "radius": float(p.radius_m), "phase": p.phase, "priority": int(p.priority),
    }, separators=(",", ":")).encode()


def _numbers(v: Any, key: str, shape: tuple[int, ...]) -> np.ndarray:
    """A float array of this shape (-1: any length) from nested lists of JSON numbers (not
    booleans, not strings), all finite; WireError("type" | "non_finite") otherwise."""
    flat: list[Any] = [v]
    for _ in shape:   # one level of lists per dimension
        if {type(x) for x in flat} != {list}:
            raise WireError("type", f"{key} must be an array of shape {_shape_text(shape)}")
        flat = [y for x in flat for y in x]
    if not {type(x) for x in flat} <= _NUMBER_TYPES:   # exact types: a boolean is not a number here
        raise WireError("type", f"{key} must hold numbers")
    try:
        a = np.array(v, dtype=float)
    except OverflowError:   # an integer past the float range
        raise WireError("non_finite", key) from None
    except ValueError:      # ragged
        raise WireError("type", f"{key} must be an array of shape {_shape_text(shape)}") from None
    if a.ndim != len(shape) or any(w != -1 and w != g for w, g in zip(shape, a.shape)):
        raise WireError("type", f"{key} must be an array of shape {_shape_text(shape)}")
    if not np.isfinite(a).all():
        raise WireError("non_finite", key)
    return a


_NUMBER_TYPES = {int, float}


def _shape_text(shape: tuple[int, ...]) -> str:
    return "x".join("N" if s < 0 else str(s) for s in shape)


def decode_plan(payload: bytes | str) -> VehiclePlan:
    """Another vehicle's plan, validated: N+1 stage times from 0, increasing; N+1 positions
    (x, y, z); N+1 symmetric positive semi-definite 2x2 covariances; a positive radius; a
    known phase; an integer priority. What it may claim: check_plausible."""
    obj, vid, stamp = _header(payload, PLAN)
    if obj.get("frame") != "world_enu":
        raise WireError("frame", f"{str(obj.get('frame'))[:40]!r} (plans are world_enu)")
    for k in ("times", "positions", "covariances"):
        if k not in obj:
            raise WireError("missing_field", k)
    times = _numbers(obj["times"], "times", (-1,))
    n = len(times)
    if n < 2 or n > MAX_PLAN_STAGES or times[0] != 0.0 or not np.all(np.diff(times) > 0.0):
        raise WireError("plan", f"times: 2 to {MAX_PLAN_STAGES}, from 0, increasing (got {n})")
    pos = _numbers(obj["positions"], "positions", (n, 3))
    covs = _numbers(obj["covariances"], "covariances", (n, 2, 2))
    scale = np.maximum(1.0, np.abs(covs).max(axis=(1, 2)))   # check_covariance's rule, for every stage at once
    if np.any(np.abs(covs - np.swapaxes(covs, 1, 2)).max(axis=(1, 2)) > 1e-9 * scale):
        raise WireError("covariance", "covariances not symmetric")
    if np.any(np.linalg.eigvalsh(covs).min(axis=1) < -1e-12 * scale):
        raise WireError("covariance", "covariances not positive semi-definite")
    radius = _num(obj, "radius")
    if radius <= 0:
        raise WireError("radius", f"{radius}")
    phase = obj.get("phase")
    if phase not in VEHICLE_PHASES:
        raise WireError("type", f"phase must be one of {VEHICLE_PHASES}, got {str(phase)[:40]!r}")
    prio = obj.get("priority", 0)
    if isinstance(prio, bool) or not isinstance(prio, int) or not -2**31 <= prio < 2**31:
        raise WireError("type", "priority must be an integer")
    try:
        return VehiclePlan(vid, stamp, times, pos, covs, radius, str(phase), prio)
    except ValueError as e:  # what the type checks beyond the decode's (its tolerances)
        raise WireError("plan", str(e)) from None


def encode_tracks(stamp: float, tracks: Sequence[tuple[str, float, np.ndarray, np.ndarray]]) -> bytes:
    return json.dumps({
        "schema": TRACKS, "stamp": stamp,
        "tracks": [
            {"id": i, "radius": float(r), "mean": np.asarray(m, float).round(4).tolist(),
             "covariance": np.asarray(c, float).round(5).tolist()}
            for i, r, m, c in tracks
        ],
    }, separators=(",", ":")).encode()


def decode_tracks(payload: bytes | str) -> dict[str, Any]:
    obj = _obj(payload)
    _schema(obj, TRACKS)
    _num(obj, "stamp")
    tr = obj.get("tracks")
    if not isinstance(tr, list):
        raise WireError("type", "tracks must be an array")
    for t in tr:
        if not isinstance(t, dict):
            raise WireError("type", "track must be an object")
        _id(t)
        _vec(t, "mean", 2)
        if "covariance" not in t:
            raise WireError("missing_field", "covariance")
        check_covariance(_mat2(t, "covariance"))
    return obj
