"""smpc_offboard.missions_kernels: the reference's compiled arithmetic gives the bits of the
numpy it replaced (the forms below are Mission.sample, Mission.project and the controller's
cross-track clamp before the kernels), on seeded times and positions along the scenarios'
missions: clipped times, a held clock, the goal, corners. Bit for bit under the tools'
numerics (numpy's einsum sums a row of three in its AVX2 order there, as when the recorded
results were made): a child process that imports `tools` first; here, within rounding."""

from __future__ import annotations

import bisect
import json
import subprocess
import sys
from pathlib import Path

import numpy as np

from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.core import missions_kernels as mk
from smpc_offboard.core.missions import Mission

ROOT = Path(__file__).resolve().parents[1]


def _ref_sample(self, tau):
    """Positions, velocities and accelerations at progress times tau (K,)."""
    tau = np.minimum(np.maximum(np.asarray(tau, dtype=float), 0.0), self.duration_s)
    # times[0] = 0 <= tau: the segment index is never negative
    idx = np.minimum(np.searchsorted(self.times, tau, side="right") - 1, len(self.times) - 2)
    frac = (tau - self.times[idx]) / self._seg_dt[idx]
    pos = self.points[idx] + frac[:, None] * self._seg_d[idx]
    vel = self._seg_vel[idx]
    vel[tau >= self.duration_s - 1e-9] = 0.0
    acc = np.empty_like(vel)
    if len(tau) > 1:
        dtau = tau[1:] - tau[:-1]
        # held clock: 0 (np.divide's where= costs more than the division when nothing is held)
        inv = 1.0 / dtau if dtau.min() > 1e-9 else np.divide(1.0, dtau, out=np.zeros_like(dtau),
                                                              where=dtau > 1e-9)
        acc[:-1] = (vel[1:] - vel[:-1]) * inv[:, None]
        acc[-1] = acc[-2]
    else:
        acc[:] = 0.0
    # bounded: corners are not infinitely sharp for the vehicle
    np.minimum(np.maximum(acc, -3.0, out=acc), 3.0, out=acc)
    return pos, vel, acc

def _ref_project(self, pos_enu_m, tau_hint, window_s=(-3.0, 6.0)):
    """Progress time of the path point nearest the position, near tau_hint."""
    p = np.asarray(pos_enu_m, dtype=float)
    lo = bisect.bisect_left(self._times_list, tau_hint + window_s[0])
    hi = max(lo + 2, bisect.bisect_left(self._times_list, tau_hint + window_s[1]) + 1)
    hi = min(hi, len(self.times))
    a = self.points[lo:hi - 1]
    if len(a) == 0:
        return min(max(float(tau_hint), 0.0), self.duration_s)
    ab = self._seg_d[lo:hi - 1]
    denom = np.maximum(self._seg_dd[lo:hi - 1], 1e-12)
    f = np.minimum(np.maximum(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0), 1.0)
    off = a + f[:, None] * ab - p
    i = int(np.argmin(np.einsum("ij,ij->i", off, off)))
    t0, t1 = self.times[lo + i], self.times[lo + i + 1]
    return float(t0 + f[i] * (t1 - t0))


def _ref_clamp_cross_track(rel, vel, limit_m):
    """Stage references (rows of rel, from the vehicle) with their horizontal component across
    the reference's direction of travel shortened to limit_m; stages at rest kept."""
    vx, vy = vel[:, 0], vel[:, 1]
    speed = np.hypot(vx, vy)
    moving = speed > 1e-6
    if not moving.any():
        return rel
    sp = np.where(moving, speed, 1.0)
    ux, uy = vx / sp, vy / sp                  # the direction of travel (arbitrary at rest, masked)
    rx, ry = rel[:, 0], rel[:, 1]
    along = rx * ux + ry * uy
    cx, cy = rx - along * ux, ry - along * uy  # the part across it
    n = np.hypot(cx, cy)
    over = moving & (n > limit_m)
    if not over.any():
        return rel
    out = rel.copy()
    f = 1.0 - limit_m / n[over]
    out[over, 0] -= cx[over] * f
    out[over, 1] -= cy[over] * f
    return out



def reference_mismatches() -> dict[str, int]:
    """Elements compared and differing over seeded samples of three scenarios' missions."""
    rng = np.random.default_rng(20261219)
    out = {"compared": 0, "differ": 0, "held": 0, "clamped": 0}
    for name in ("env1", "env2", "short"):
        sc = load_scenario(ROOT / "scenarios" / f"{name}.toml")
        m = Mission(sc.mission, sc.vehicle.start_enu_m)
        for trial in range(150):
            tau0 = rng.uniform(-2.0, m.duration_s + 2.0)
            scale = 0.0 if trial % 10 == 0 else rng.uniform(0.2, 1.0)   # a held clock now and then
            tau = tau0 + 0.1 * np.arange(31) * scale
            r = m.sample(tau)
            got, want = (r.pos_enu_m, r.vel_enu_m_s, r.acc_enu_m_s2), _ref_sample(m, tau)
            p = m.sample(np.array([tau0])).pos_enu_m[0] + rng.normal(0, 3.0, 3)
            p.setflags(write=False)
            pr, pr_ref = m.project(p, tau0), _ref_project(m, p, tau0)
            rel = got[0] - p
            vel = got[1]
            cc, cc_ref = mk.clamp_cross_track(rel, vel, 1.0), _ref_clamp_cross_track(rel, vel, 1.0)
            pairs = [(got[0], want[0]), (got[1], want[1]), (got[2], want[2]), (np.array([pr]), np.array([pr_ref])),
                     (cc, cc_ref)]
            for g, w in pairs:
                assert g.shape == w.shape
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
                out["compared"] += w.size
                out["differ"] += int(np.count_nonzero(g != w))
            out["held"] += scale == 0.0
            out["clamped"] += bool(np.any(cc != rel))
    return out


def test_reference_is_the_numpy_ones_bit_for_bit() -> None:
    code = ("import json, tools; from tests.test_missions_kernels import reference_mismatches as f; "
            "print(json.dumps(f()))")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         check=True)
    got = json.loads(run.stdout.strip().splitlines()[-1])
    assert got["compared"] == 3 * 150 * (3 * 31 * 3 + 1 + 31 * 3) and got["differ"] == 0, got
    assert got["held"] == 45 and got["clamped"] > 100, got
    assert reference_mismatches()["compared"] == got["compared"]  # unpinned: within rounding
