"""The obstacles' true motion and a simulated detector. Pure: time is passed in, seeded.

Motion per scenario obstacle:
- `gaussian` (the paper's Fig. 3): the true position is redrawn around a fixed mean with
  the given covariance at `redraw_hz`;
- `random_walk`: Brownian motion with the given diffusion, reflected to stay within
  `max_offset_m` of the centre;
- `constant_velocity`: white-noise acceleration (std `accel_noise_m_s2`, continuous PSD
  sigma^2), speed bounded by `max_speed_m_s`;
- `static`: never moves.
The detector measures each obstacle at `rate_hz` with Gaussian noise, drops detections with
probability `dropout`, delivers them `delay_s` late (stamped with the measurement time), and
can be silenced for an outage while the world goes on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from smpc_offboard.contracts.scenario import DetectorSpec, ObstacleSpec
from smpc_offboard.contracts.types import Detection

F64 = NDArray[np.float64]
_ZERO2 = np.zeros(2)


@dataclass
class TrueObstacle:
    spec: ObstacleSpec
    pos: F64
    vel: F64
    next_redraw_s: float = 0.0
    redrawn: bool = False  # set at each redraw (for the truth stream)
    redraws: int = 0


@dataclass(frozen=True)
class SimDetection:
    obstacle_id: str
    stamp: float            # measurement time
    deliver_at: float       # when it comes out of the detector (stamp + delay)
    position_enu_m: F64
    radius_m: float
    covariance_m2: F64


def normal_factor(cov: F64) -> F64:
    """The factor with which numpy's Generator.multivariate_normal (its default 'svd') turns
    standard normals z into a draw, mean + z @ factor, bit for bit: an SVD per covariance
    instead of per draw (a redraw at 10 Hz per obstacle, a motion step per 10 ms)."""
    u, s, _vh = np.linalg.svd(np.asarray(cov, float))
    return np.asarray((u * np.sqrt(s)).T)


class ObstacleWorld:
    """True obstacle motion. `advance(t)` moves every obstacle to time t (monotonic)."""

    def __init__(self, obstacles: tuple[ObstacleSpec, ...], seed: int, t0: float = 0.0,
                 max_step_s: float = 0.01) -> None:
        self.rng = np.random.default_rng(seed)
        self.t = t0
        self.t0 = t0
        self.max_step = max_step_s
        self.obs = []
        self._factors: dict[tuple[float, ...], F64] = {}  # normal_factor per covariance
        for o in obstacles:
            c = np.asarray(o.center_enu_m, float)
            ob = TrueObstacle(o, c.copy(), np.asarray(o.velocity_enu_m_s, float).copy(), t0)
            self.obs.append(ob)
        self._redraw_due(t0)

    def _redraw_due(self, t: float) -> None:
        for ob in self.obs:  # `redrawn` stays set until the consumer clears it
            if ob.spec.motion == "gaussian" and t >= ob.next_redraw_s - 1e-9:
                ob.pos = self._draw(np.asarray(ob.spec.center_enu_m, float), ob.spec.covariance_m2)
                # a fixed schedule t0 + n / redraw_hz, by index so rounding never accumulates
                period = 1.0 / ob.spec.redraw_hz
                ob.redraws = max(ob.redraws + 1, int(np.floor((t - self.t0) / period + 1e-9)) + 1)
                ob.next_redraw_s = self.t0 + ob.redraws * period
                ob.redrawn = True

    def advance(self, t: float) -> None:
        if t < self.t:
            return
        while self.t < t - 1e-12:
            dt = min(self.max_step, t - self.t)
            # stop exactly at redraw instants so redraws happen on schedule
            due = [ob.next_redraw_s for ob in self.obs if ob.spec.motion == "gaussian"]
            nxt = min(due, default=np.inf)
            if self.t < nxt < self.t + dt:
                dt = nxt - self.t
            for ob in self.obs:
                self._move(ob, dt)
            self.t = t if t - (self.t + dt) < 1e-9 else self.t + dt
            self._redraw_due(self.t)

    def _move(self, ob: TrueObstacle, dt: float) -> None:
        s = ob.spec
        if s.motion == "random_walk":
            step = self.rng.normal(0.0, np.sqrt(s.diffusion_m2_s * dt), 2)
            ob.vel = step / dt if dt > 0 else np.zeros(2)
            ob.pos = ob.pos + step
            c = np.asarray(s.center_enu_m)
            off = ob.pos - c
            n = float(np.linalg.norm(off))
            if n > s.max_offset_m:  # reflect back inside the allowed disc
                ob.pos = c + off * (2 * s.max_offset_m - n) / n
        elif s.motion == "constant_velocity":
            # exact discretization of white-noise acceleration with PSD sigma^2
            q = s.accel_noise_m_s2 ** 2
            cov = q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
            for ax in range(2):
                w = self._draw(_ZERO2, cov)
                ob.pos[ax] += ob.vel[ax] * dt + w[0]
                ob.vel[ax] += w[1]
            sp = float(np.linalg.norm(ob.vel))
            if sp > s.max_speed_m_s:
                ob.vel *= s.max_speed_m_s / sp

    def _draw(self, mean: F64, cov: F64 | tuple[tuple[float, float], tuple[float, float]]) -> F64:
        """self.rng.multivariate_normal(mean, cov), the same draw, with the factor kept."""
        key = tuple(np.asarray(cov, float).ravel().tolist())
        fac = self._factors.get(key)
        if fac is None:
            if len(self._factors) >= 256:  # the motion step's dt varies a little: stay bounded
                self._factors.clear()
            fac = self._factors[key] = normal_factor(np.asarray(cov, float))
        return np.asarray(mean + self.rng.standard_normal(2) @ fac)

    def truth(self) -> list[tuple[str, F64, float, F64]]:
        return [(ob.spec.id, ob.pos.copy(), ob.spec.radius_m, ob.vel.copy()) for ob in self.obs]


@dataclass
class Detector:
    """Measures the world at a fixed rate; noise, dropout, delay, outages. Seeded."""

    spec: DetectorSpec
    seed: int
    t0: float = 0.0
    noise_m: float | None = None
    outages: list[tuple[float, float]] = field(default_factory=list)  # (start, duration) from t0
    rng: np.random.Generator = field(init=False)
    next_t: float = field(init=False)
    pending: list[SimDetection] = field(default_factory=list)
    measured: int = 0
    dropped: int = 0
    silenced: int = 0

    def __post_init__(self) -> None:
        self.rng = np.random.default_rng(self.seed)
        self.next_t = self.t0
        if self.noise_m is None:
            self.noise_m = self.spec.noise_m

    def in_outage(self, t: float) -> bool:
        return any(s <= t - self.t0 < s + d for s, d in self.outages)

    def due(self, t: float) -> bool:
        return t >= self.next_t - 1e-12

    def measure(self, t: float, world: ObstacleWorld) -> None:
        """Take the scheduled measurement of every obstacle at time t (world already at t)."""
        self.next_t += 1.0 / self.spec.rate_hz
        if self.next_t < t:
            self.next_t = t + 1.0 / self.spec.rate_hz
        sigma = float(self.noise_m or 0.0)
        cov = np.eye(2) * max(sigma, 1e-3) ** 2
        for oid, pos, r, _ in world.truth():
            if self.in_outage(t):
                self.silenced += 1
                continue
            if self.spec.dropout > 0 and self.rng.random() < self.spec.dropout:
                self.dropped += 1
                continue
            z = pos + self.rng.normal(0.0, sigma, 2) if sigma > 0 else pos.copy()
            self.pending.append(SimDetection(oid, t, t + self.spec.delay_s, z, r, cov))
            self.measured += 1

    def detections(self, t: float, world: ObstacleWorld) -> list[Detection]:
        """At time t (the world already there): measure if due, and what is released now, as the
        daemon's feed receives it (the in-process simulators' detector)."""
        if self.due(t):
            self.measure(t, world)
        return [Detection(d.obstacle_id, d.stamp, d.position_enu_m, d.radius_m, d.covariance_m2)
                for d in self.release(t)]

    def release(self, t: float) -> list[SimDetection]:
        """Detections whose delay has passed, in measurement order."""
        out = [d for d in self.pending if d.deliver_at <= t + 1e-12]
        if out:
            self.pending = [d for d in self.pending if d.deliver_at > t + 1e-12]
        return out
