"""The mock's per-step arithmetic, compiled (numba): the rigid body's RK4 and PX4's inner
loops (attitude P, rate PID, mixer), and the quaternion <-> matrix conversions the frame
flips use. They run at the autopilot's rate, 250 Hz, where the interpreter's cost per float
operation would be most of the simulator's vehicle side.

Each kernel is the plain arithmetic of its formula; its specification is the numpy form in
tests/test_mock_kernels.py, which it matches to a relative 1e-12 (not bit for bit: the
order of a sum is the compiler's business). The constants (gains, limits, the airframe's)
are computed by the caller and passed in; the kernels do the per-step sums and products.
Compiled on first use and cached beside this file.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

G = 9.80665  # m/s^2, the one home of g for the mock (plant.G is this)


@njit(cache=True)
def rigid_body_rhs(x: np.ndarray, fc: np.ndarray, body: np.ndarray, wind: np.ndarray, out: np.ndarray) -> None:
    """dx/dt of the 17-state vector [p, v, q, w, F] (eq. 1-2, the rotors' first-order lag).

    body = [mass, Ixx, Iyy, Izz, drag / mass, motor tau, then the moment rows of the
    allocation (Mx, My, Mz) x 4 rotors]; fc: the rotors' commanded thrusts (N)."""
    qw, qx, qy, qz = x[6], x[7], x[8], x[9]
    vx, vy, vz = x[3], x[4], x[5]
    wx, wy, wz = x[10], x[11], x[12]
    f0, f1, f2, f3 = x[13], x[14], x[15], x[16]
    m, ix, iy, iz, cd, tau = body[0], body[1], body[2], body[3], body[4], body[5]
    n = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    nw, nx, ny, nz = qw / n, qx / n, qy / n, qz / n
    # the thrust axis (body z) in ENU: the rotation matrix's third column
    zx, zy, zz = 2.0 * (nx * nz + nw * ny), 2.0 * (ny * nz - nw * nx), 1.0 - 2.0 * (nx * nx + ny * ny)
    ta = (f0 + f1 + f2 + f3) / m
    out[0], out[1], out[2] = vx, vy, vz
    out[3] = zx * ta - cd * (vx - wind[0])
    out[4] = zy * ta - cd * (vy - wind[1])
    out[5] = zz * ta - G - cd * (vz - wind[2])
    mx = body[6] * f0 + body[7] * f1 + body[8] * f2 + body[9] * f3
    my = body[10] * f0 + body[11] * f1 + body[12] * f2 + body[13] * f3
    mz = body[14] * f0 + body[15] * f1 + body[16] * f2 + body[17] * f3
    hx, hy, hz = ix * wx, iy * wy, iz * wz           # Euler: I dw = M - w x (I w)
    # dq = q * (0, w) / 2 (the body rates in FLU)
    out[6] = -0.5 * (qx * wx + qy * wy + qz * wz)
    out[7] = 0.5 * (qw * wx + qy * wz - qz * wy)
    out[8] = 0.5 * (qw * wy - qx * wz + qz * wx)
    out[9] = 0.5 * (qw * wz + qx * wy - qy * wx)
    out[10] = (mx - (wy * hz - wz * hy)) / ix
    out[11] = (my - (wz * hx - wx * hz)) / iy
    out[12] = (mz - (wx * hy - wy * hx)) / iz
    for i in range(4):
        out[13 + i] = (fc[i] - x[13 + i]) / tau


@njit(cache=True)
def rk4_step(x0: np.ndarray, fc: np.ndarray, body: np.ndarray, wind: np.ndarray, dt: float) -> np.ndarray:
    """One classical RK4 step of rigid_body_rhs, the attitude quaternion renormalized."""
    n_x = x0.shape[0]
    k1, k2, k3, k4 = np.empty(n_x), np.empty(n_x), np.empty(n_x), np.empty(n_x)
    xs = np.empty(n_x)
    h = 0.5 * dt
    rigid_body_rhs(x0, fc, body, wind, k1)
    for i in range(n_x):
        xs[i] = x0[i] + h * k1[i]
    rigid_body_rhs(xs, fc, body, wind, k2)
    for i in range(n_x):
        xs[i] = x0[i] + h * k2[i]
    rigid_body_rhs(xs, fc, body, wind, k3)
    for i in range(n_x):
        xs[i] = x0[i] + dt * k3[i]
    rigid_body_rhs(xs, fc, body, wind, k4)
    c6 = dt / 6.0
    x = np.empty(n_x)
    for i in range(n_x):
        x[i] = x0[i] + c6 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i])
    n = math.sqrt(x[6] * x[6] + x[7] * x[7] + x[8] * x[8] + x[9] * x[9])
    for i in range(6, 10):
        x[i] = x[i] / n
    return x


@njit(cache=True)
def thrust_curve(cmd: np.ndarray, k: float, fmax: float) -> np.ndarray:
    """Rotor thrusts (N) from normalized commands c in [0, 1], PX4's THR_MDL_FAC model:
    f / fmax = k c^2 + (1 - k) c."""
    out = np.empty(cmd.shape[0])
    for i in range(cmd.shape[0]):
        c = min(max(cmd[i], 0.0), 1.0)
        out[i] = fmax * (k * c * c + (1.0 - k) * c)
    return out


@njit(cache=True)
def thrust_curve_inverse(x: float, k: float) -> float:
    """The normalized command c whose thrust is the fraction x of fmax: the positive root of
    k c^2 + (1 - k) c = x (linear when k is 0)."""
    if k < 1e-9:
        return x
    return (math.sqrt((1.0 - k) * (1.0 - k) + 4.0 * k * x) - (1.0 - k)) / (2.0 * k)


@njit(cache=True)
def quat_mul(aw: float, ax: float, ay: float, az: float,
             bw: float, bx: float, by: float, bz: float) -> tuple[float, float, float, float]:
    """The Hamilton product a * b (w first): b's rotation, then a's (the mock's one home of it)."""
    return (aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw)


@njit(cache=True)
def attitude_rates(q: np.ndarray, q_sp: np.ndarray, yaw_weight: float, gains: np.ndarray,
                   limits: np.ndarray) -> np.ndarray:
    """PX4's AttitudeControl: the body-rate setpoint (FLU) of attitude q towards q_sp.

    The reduced attitude is the shortest rotation taking the thrust axis ez to the desired
    one ezd; the yaw is mixed in by MC_YAW_WEIGHT; the error quaternion times the P gains
    (roll, pitch, yaw), clipped to the rate limits (rad/s)."""
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    dw, dx, dy, dz = q_sp[0], q_sp[1], q_sp[2], q_sp[3]
    # the third columns of the two rotation matrices
    ex, ey, ez = 2.0 * (qx * qz + qw * qy), 2.0 * (qy * qz - qw * qx), 1.0 - 2.0 * (qx * qx + qy * qy)
    fx, fy, fz = 2.0 * (dx * dz + dw * dy), 2.0 * (dy * dz - dw * dx), 1.0 - 2.0 * (dx * dx + dy * dy)
    ax, ay, az = ey * fz - ez * fy, ez * fx - ex * fz, ex * fy - ey * fx   # ez x ezd
    cosang = min(max(ex * fx + ey * fy + ez * fz, -1.0), 1.0)
    rw = math.sqrt(max((1.0 + cosang) / 2.0, 0.0))
    if rw > 1e-6:
        r0, r1, r2, r3 = rw, ax / (2.0 * rw), ay / (2.0 * rw), az / (2.0 * rw)
    else:
        r0, r1, r2, r3 = 0.0, 1.0, 0.0, 0.0
    n = math.sqrt(r0 * r0 + r1 * r1 + r2 * r2 + r3 * r3)
    red = quat_mul(r0 / n, r1 / n, r2 / n, r3 / n, qw, qx, qy, qz)  # the reduced attitude setpoint
    mix = quat_mul(red[0], -red[1], -red[2], -red[3], dw, dx, dy, dz)
    if mix[0] < 0:
        mix = (-mix[0], -mix[1], -mix[2], -mix[3])
    mw = math.cos(yaw_weight * math.acos(min(max(mix[0], -1.0), 1.0)))
    mz = math.sin(yaw_weight * math.asin(min(max(mix[3], -1.0), 1.0)))
    qd = quat_mul(red[0], red[1], red[2], red[3], mw, 0.0, 0.0, mz)
    qe = quat_mul(qw, -qx, -qy, -qz, qd[0], qd[1], qd[2], qd[3])
    sgn = -2.0 if qe[0] < 0 else 2.0
    out = np.empty(3)
    e = (qe[1], qe[2], qe[3])
    for i in range(3):
        out[i] = min(max(sgn * e[i] * gains[i], -limits[i]), limits[i])
    return out


@njit(cache=True)
def rate_pid(rates: np.ndarray, rate_sp: np.ndarray, dt: float, integrate: bool, gains: np.ndarray,
             rate_int: np.ndarray, prev_rates: np.ndarray) -> np.ndarray:
    """Body-rate PID (normalized torques out); gains (3, 3): rows roll, pitch, yaw of (P, I, D).
    rate_int (the integrators, clipped to +-0.3) and prev_rates (for the D term) are updated."""
    out = np.empty(3)
    for i in range(3):
        wi = rates[i]
        err = rate_sp[i] - wi
        dw = (wi - prev_rates[i]) / dt
        prev_rates[i] = wi
        if integrate:
            rate_int[i] = min(max(rate_int[i] + gains[i, 1] * err * dt, -0.3), 0.3)
        out[i] = gains[i, 0] * err + rate_int[i] - gains[i, 2] * dw
    return out


@njit(cache=True)
def mix(thrust: float, torque: np.ndarray, m_max: np.ndarray, e_inv: np.ndarray, f_min: float, f_max: float,
        k: float) -> np.ndarray:
    """PX4's mixer: normalized collective and torques -> rotor commands, roll and pitch kept
    ahead of yaw.

    e_inv (4, 4) inverts the allocation [total thrust; Mx; My; Mz] = E f; m_max: the
    torques (N m) a normalized torque of 1 means; f_min, f_max: a rotor's thrust limits (N);
    k: THR_MDL_FAC (the commands invert the thrust curve)."""
    t_n, mx, my = 4.0 * f_max * thrust, torque[0] * m_max[0], torque[1] * m_max[1]
    f_rp = np.empty(4)
    for i in range(4):
        f_rp[i] = e_inv[i, 0] * t_n + e_inv[i, 1] * mx + e_inv[i, 2] * my
    # desaturate roll and pitch by moving the collective, as far as the other end allows
    over, under = np.max(f_rp) - f_max, f_min - np.min(f_rp)
    shift = 0.0
    if over > 0.0 and under <= 0.0:
        shift = -min(over, -under)
    elif under > 0.0 and over <= 0.0:
        shift = min(under, -over)
    f_yaw = np.empty(4)
    mz = torque[2] * m_max[2]
    for i in range(4):
        f_rp[i] += shift
        f_yaw[i] = e_inv[i, 3] * mz
    # then yaw, scaled down so that it saturates no rotor further
    s = 1.0
    for i in range(4):
        if f_yaw[i] > 1e-12:
            s = min(s, max(f_max - f_rp[i], 0.0) / f_yaw[i])
        elif f_yaw[i] < -1e-12:
            s = min(s, max(f_rp[i] - f_min, 0.0) / -f_yaw[i])
    out = np.empty(4)
    for i in range(4):
        f = min(max(f_rp[i] + s * f_yaw[i], f_min), f_max)
        out[i] = thrust_curve_inverse(f / f_max, k)
    return out


@njit(cache=True)
def dcm_rows(w: float, x: float, y: float, z: float) -> tuple[tuple[float, float, float], tuple[float, float, float],
                                                              tuple[float, float, float]]:
    """The rotation matrix of the unit quaternion (w, x, y, z), as rows."""
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


@njit(cache=True)
def dcm_to_quat(a00: float, a01: float, a02: float, a10: float, a11: float, a12: float, a20: float, a21: float,
                a22: float) -> tuple[float, float, float, float]:
    """The unit quaternion (w >= 0) of a rotation matrix (Shepperd's branches on the largest
    diagonal term)."""
    tr = a00 + a11 + a22
    if tr > 0:
        s = 2.0 * math.sqrt(tr + 1.0)
        q0, q1, q2, q3 = 0.25 * s, (a21 - a12) / s, (a02 - a20) / s, (a10 - a01) / s
    elif a00 > a11 and a00 > a22:
        s = 2.0 * math.sqrt(1.0 + a00 - a11 - a22)
        q0, q1, q2, q3 = (a21 - a12) / s, 0.25 * s, (a01 + a10) / s, (a02 + a20) / s
    elif a11 > a22:
        s = 2.0 * math.sqrt(1.0 + a11 - a00 - a22)
        q0, q1, q2, q3 = (a02 - a20) / s, (a01 + a10) / s, 0.25 * s, (a12 + a21) / s
    else:
        s = 2.0 * math.sqrt(1.0 + a22 - a00 - a11)
        q0, q1, q2, q3 = (a10 - a01) / s, (a02 + a20) / s, (a12 + a21) / s, 0.25 * s
    n = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
    w, x, y, z = q0 / n, q1 / n, q2 / n, q3 / n
    return (w, x, y, z) if w >= 0 else (-w, -x, -y, -z)


@njit(cache=True)
def flip_frames(w: float, x: float, y: float, z: float) -> tuple[float, float, float, float]:
    """ENU/FLU <-> NED/FRD of an attitude quaternion: dcm_to_quat(T R(q) B), T swapping rows x
    and y and negating row z, B negating columns y and z."""
    (r00, r01, r02), (r10, r11, r12), (r20, r21, r22) = dcm_rows(w, x, y, z)
    return dcm_to_quat(r10, -r11, -r12, r00, -r01, -r02, -r20, r21, r22)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel now, not at the first step: a process
    that runs in real time calls this before it says it is ready (about 0.5 s, LLVM's start-up)."""
    x = np.zeros(17)
    x[6] = 1.0
    body = np.ones(18)
    zeros3 = np.zeros(3)
    rk4_step(x, thrust_curve(np.zeros(4), 0.0, 1.0), body, zeros3, 0.004)
    rigid_body_rhs(x, np.zeros(4), body, zeros3, np.empty(17))
    quat_mul(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0)
    rates = attitude_rates(x[6:10], x[6:10], 0.4, np.ones(3), np.ones(3))
    torque = rate_pid(zeros3, rates, 0.004, True, np.ones((3, 3)), np.zeros(3), np.zeros(3))
    mix(0.5, torque, np.ones(3), np.eye(4), 0.0, 1.0, 0.5)
    thrust_curve_inverse(0.5, 0.5)
    flip_frames(1.0, 0.0, 0.0, 0.0)
    dcm_rows(1.0, 0.0, 0.0, 0.0)
    dcm_to_quat(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0)


if __name__ == "__main__":  # `python -m mock_vehicle.kernels`: fill the cache (make install does)
    import time

    t0 = time.perf_counter()
    warm_up()
    print(f"mock_vehicle.kernels: compiled or loaded from the cache in {time.perf_counter() - t0:.1f} s")
