"""smpc_offboard.chance_kernels: the obstacle rows' compiled arithmetic gives the bits of the
numpy it replaced (the reference forms below are chance.py's and the controller's before the
kernels), on seeded operands of the controller's shapes: obstacles dead ahead (steered
normals), degenerate offsets, sides kept and flipped, rows the vehicle is past (the recovery
ramp). Bit for bit under the tools' numerics (numpy's arctan2 is libm's there, as when the
recorded results were made): a child process that imports `tools` first; in this process,
within rounding."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np

from smpc_offboard.core import chance
from smpc_offboard.core import chance_kernels as ck

ROOT = Path(__file__).resolve().parents[1]
K, N = 5, 30


def _ref_rows(p0, vel, mu, sig, rad, lin, direction, prev, hyst, min_angle, r_safe, z, stage_t, rec):
    """The controller's obstacle rows before chance_kernels (numpy)."""
    off = lin - mu
    dist = np.hypot(off[..., 0], off[..., 1])
    clearance = dist.min(axis=1) - rad
    norm = max(math.hypot(direction[0], direction[1]), 1e-12)
    lateral = (p0[:2] - mu[:, 0]) @ np.array([-direction[1] / norm, direction[0] / norm])
    fresh = np.where(lateral >= 0.0, 1.0, -1.0)
    flip = lateral * prev < -hyst
    sides = np.where(prev == 0.0, fresh, np.where(flip, -prev, prev))
    a = off / np.maximum(dist, 1e-12)[..., None]
    degenerate = dist <= 1e-9
    if degenerate.any():
        a[degenerate] = (0.0, 1.0)
    dx, dy = float(direction[0]) / norm, float(direction[1]) / norm
    ahead = (lin - mu) @ np.array([dx, dy]) < 0.0
    if ahead.any():
        frame = np.array([[-dx, -dy], [-dy, dx]]).T
        along = a @ frame
        alpha = np.arctan2(sides[:, None] * along[..., 1], along[..., 0])
        fix = ahead & (alpha < min_angle)
        if fix.any():
            c, s = math.cos(min_angle), math.sin(min_angle)
            turned = c * np.array([-dx, -dy]) + s * sides[:, None, None] * np.array([-dy, dx])
            a = np.where(fix[..., None], turned, a)
    ax, ay = a[..., 0], a[..., 1]
    spread = ax * ax * sig[..., 0, 0] + ax * ay * (sig[..., 0, 1] + sig[..., 1, 0]) + ay * ay * sig[..., 1, 1]
    back_off = z[:, None] * np.sqrt(np.maximum(spread, 0.0))
    b = a[..., 0] * mu[..., 0] + a[..., 1] * mu[..., 1] + (rad[:, None] + r_safe) + back_off
    base = a[..., 0] * mu[..., 0] + a[..., 1] * mu[..., 1] + rad[:, None]
    b_rel = b - a @ p0[:2]
    if rec > 0.0 and (b_rel > 0.0).any():
        v_n = a @ vel[:2]
        ramp = v_n * stage_t + 0.5 * rec * stage_t * stage_t
        b_rel = np.where(b_rel > 0.0, np.minimum(b_rel, ramp), b_rel)
    # the solved plan on its rows (the controller's _accept before plan_rows)
    z = _plan(lin, p0)
    resid = a[..., 0] * z[:, 0] + a[..., 1] * z[:, 1] - b_rel
    plan = [resid, b_rel + a @ p0[:2], np.abs(resid) < 1e-3, resid < -1e-3, resid < 1e-3,
            np.array([np.count_nonzero(resid < 1e-3)]), np.array([(resid[:, :10] < 0.05).any()])]
    return [off, dist, clearance, sides, a, spread, b, base, b_rel, *plan]


def _plan(lin: np.ndarray, p0: np.ndarray) -> np.ndarray:
    """A plan near the linearization points, in the QP's frame (from the vehicle)."""
    return np.ascontiguousarray(lin - p0[:2] + 0.3 * np.sin(np.arange(len(lin)))[:, None])


def _case(rng: np.random.Generator, trial: int):
    p0 = np.array([rng.uniform(-10, 10), rng.uniform(-3, 3), 10.0])
    p0.setflags(write=False)
    vel = np.array([rng.uniform(0, 3), rng.normal(), 0.0])
    vel.setflags(write=False)
    heading = rng.normal() * 0.3
    direction = np.array([math.cos(heading), math.sin(heading)]) * rng.uniform(0.5, 2.0)
    stage_t = 0.1 * np.arange(1, N + 1)
    lin = p0[:2] + stage_t[:, None] * np.array([3.0, 0.2 * rng.normal()])
    # obstacles around the path, some dead ahead, some the vehicle is inside the margin of
    centres = p0[:2] + np.column_stack([rng.uniform(-5, 15, K), rng.normal(0, 2, K)])
    mu = centres[:, None, :] + rng.normal(0, 0.05, (K, N, 2)).cumsum(axis=1)
    if trial % 4 == 0:
        mu[0] = lin  # degenerate: the linearization points on the mean
    g = rng.normal(size=(K, N, 2, 2)) * 0.5
    sig = g @ np.swapaxes(g, -1, -2) + 0.01 * np.eye(2)
    rad = rng.uniform(0.5, 5.0, K)
    prev = rng.choice([0.0, 1.0, -1.0], K)
    z = rng.uniform(0.5, 3.5, K)
    rec = 0.0 if trial % 3 == 0 else 2.0
    return p0, vel, mu, sig, rad, lin, direction, prev, 0.5, math.radians(25.0), 0.4, z, stage_t, rec


def _kernel_rows(p0, vel, mu, sig, rad, lin, direction, prev, hyst, min_angle, r_safe, z, stage_t, rec):
    off, dist, clearance = ck.clearances(lin, mu, rad)
    dx, dy = chance.unit_direction(direction)
    sides, a, spread = ck.normals_and_spread(p0[:2], mu, sig, off, dist, lin, dx, dy, np.array([-dy, dx]), prev,
                                             hyst, min_angle, math.cos(min_angle), math.sin(min_angle))
    b, base = ck.offsets(a, mu, rad, r_safe, z, spread)
    b_rel = ck.relative_offsets(a, b, p0[:2], vel[:2], stage_t, rec)
    resid, b_world, tight, inside, boundary, count, held = ck.plan_rows(a, b_rel, _plan(lin, p0), p0[:2], 10)
    plan = [resid, b_world, tight, inside, boundary, np.array([count]), np.array([held])]
    return [off, dist, clearance, sides, a, spread, b, base, b_rel, *plan]


def row_mismatches() -> dict[str, int]:
    """Elements compared and differing, kernels against the numpy forms, over 200 seeded
    cases; and how many cases steered a normal, kept a side, and relaxed a row."""
    rng = np.random.default_rng(20261219)
    out = {"compared": 0, "differ": 0, "steered": 0, "flipped_or_kept": 0, "relaxed": 0, "degenerate": 0,
           "on_rows": 0}
    for trial in range(200):
        case = _case(rng, trial)
        got, want = _kernel_rows(*case), _ref_rows(*case)
        for g, w in zip(got, want, strict=True):
            assert g.shape == w.shape
            if g.dtype == np.bool_:
                assert np.array_equal(g, w)  # a row at its threshold to the last bit would be a flake; none is
            else:
                np.testing.assert_allclose(g, w, rtol=1e-12, atol=1e-12)
            out["compared"] += w.size
            out["differ"] += int(np.count_nonzero(g != w))
        a, off, dist = got[4], got[0], got[1]
        plain = off / np.maximum(dist, 1e-12)[..., None]
        out["steered"] += bool(np.any((a != plain).all(axis=-1) & (dist > 1e-9)))
        out["flipped_or_kept"] += bool(np.any(case[7] != 0.0))
        out["degenerate"] += bool(np.any(dist <= 1e-9))
        b_plain = got[6] - np.einsum("knj,j->kn", a, case[0][:2])
        out["relaxed"] += bool(np.any(np.abs(got[8] - b_plain) > 1e-9))
        out["on_rows"] += int(got[11].sum())
    return out


def test_rows_are_the_numpy_ones_bit_for_bit() -> None:
    code = "import json, tools; from tests.test_chance_kernels import row_mismatches as f; print(json.dumps(f()))"
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=300,
                         check=True)
    got = json.loads(out.stdout.strip().splitlines()[-1])
    assert got["compared"] == 200 * (K * (N * 2 + N + 1 + N * 2 + N + N * 3 + 5 * N) + K + 2), got
    assert got["differ"] == 0, got
    # every branch taken in many cases
    assert got["steered"] > 50 and got["flipped_or_kept"] > 150 and got["relaxed"] > 20 and got["degenerate"] == 50, got
    assert got["on_rows"] > 0, got  # some plan stages within 1 mm of their row
    here = row_mismatches()  # unpinned: within rounding (asserted inside)
    assert here["compared"] == got["compared"]


def test_chance_functions_keep_their_shapes() -> None:
    """chance.py's plain functions run the kernels on any leading shape."""
    rng = np.random.default_rng(1)
    off = rng.normal(size=(3, 4, 2))
    n = chance.unit_normals(off, np.hypot(off[..., 0], off[..., 1]))
    assert n.shape == (3, 4, 2)
    np.testing.assert_allclose(np.hypot(n[..., 0], n[..., 1]), 1.0)
    assert np.array_equal(chance.unit_normals(np.zeros(2), np.array(0.0)), [0.0, 1.0])
    s = chance.normal_spread(n[0], np.tile(np.diag([4.0, 1.0]), (4, 1, 1)))
    np.testing.assert_allclose(s, 4.0 * n[0, :, 0] ** 2 + n[0, :, 1] ** 2)
    b = chance.half_space_offsets(np.array([1.0, 0.0]), np.array([2.0, 5.0]), np.eye(2), 1.0, 0.5, 0.5)
    assert b.shape == () and math.isclose(float(b), 3.5)


def test_nearest_distances_are_numpys() -> None:
    """The risk allocation's distances (the controller's _ahead and _gap_floor before the
    kernels): bit for bit, element-wise arithmetic only (no BLAS, no SIMD-dependent ufunc)."""
    rng = np.random.default_rng(20261219)
    for trial in range(100):
        k = 1 + trial % 7
        means = rng.normal(size=(k, N, 2)) * 20.0
        means_xy = means[:, 0]                        # a strided view, as the controller's
        path = rng.normal(size=(40, 2)) * 30.0
        d2 = ck.nearest_d2(np.ascontiguousarray(means_xy), path)
        assert np.array_equal(d2, ((means_xy[:, None, :] - path[None, :, :]) ** 2).sum(axis=2).min(axis=1))
        if k < 2:
            continue
        radii, sel = rng.uniform(0.5, 5.0, k), rng.permutation(k)[:max(1, k - 1)]
        if trial % 5 == 0:
            means_xy = np.round(means_xy / 10.0) * 10.0   # ties: the first nearest, as np.argmin
        room = ck.gap_room(np.ascontiguousarray(means_xy), radii, sel, 0.4, 2.0)
        ref = ((means_xy[sel][:, None, :] - means_xy[None, :, :]) ** 2).sum(axis=2)
        ref[np.arange(len(sel)), sel] = np.inf
        j = np.argmin(ref, axis=1)
        gap = np.sqrt(ref[np.arange(len(sel)), j]) - radii[sel] - radii[j]
        assert np.array_equal(room, 0.5 * (gap - 2.0 * 0.4 - 2.0)), trial


def test_spreads_and_row_median_are_numpys() -> None:
    """The risk allocation's spreads (the controller's before the kernel): np.median's bits,
    odd and even stage counts, ties and the 1e-12 floor among them."""
    rng = np.random.default_rng(20261219)
    for trial in range(200):
        n = 29 + trial % 4
        raw = rng.gamma(0.5, 1.0, size=(1 + trial % 6, n))
        raw[:, ::7] = 0.0 if trial % 3 == 0 else raw[:, ::7]
        if trial % 5 == 0:
            raw[:, : n // 2] = raw[0, 0]  # ties
        assert np.array_equal(ck.row_median(raw), np.median(raw, axis=1))
        spread, sigma, sig_obs = ck.spreads(raw)
        want = np.maximum(raw, 1e-12)
        assert np.array_equal(spread, want) and np.array_equal(sigma, np.sqrt(want))
        assert np.array_equal(sig_obs, np.sqrt(np.median(np.sqrt(want) * np.sqrt(want), axis=1)))
