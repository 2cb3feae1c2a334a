"""Plots of a flight log (matplotlib): 2-D path with obstacles and uncertainty ellipses, a
3-D view, the true distance to each obstacle (with the collision steps marked) beside the
distance to its estimate, against the collision limit (the paper's Fig. 9-14),
and the solve-time histogram."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from smpc_offboard.io.flightlog import read_log

Tracks = dict[str, list[Any]]


def plot_log(log: Path, out: Path | None = None, scenario: str | None = None) -> list[Path]:
    """The four figures of a flight log, as PNG files in out (default: beside the log)."""
    import matplotlib

    matplotlib.use("Agg")
    recs = [r for r in read_log(log) if "state" in r]
    if not recs:
        raise ValueError(f"{log}: no tick records")
    out = out or log.with_suffix("")
    out.mkdir(parents=True, exist_ok=True)
    t = np.array([r["t"] for r in recs])
    t = t - t[0]
    pos = np.array([r["state"]["pos"] for r in recs])
    tracks: Tracks = {}
    for ti, r in zip(t, recs, strict=True):
        for tr in r.get("tracks", []):
            tracks.setdefault(tr["id"], []).append((ti, tr["mean"], tr["cov"], tr["r"], tr["clearance"]))
    return [_path_2d(pos, tracks, out / "path_2d.png"), _path_3d(pos, tracks, out / "path_3d.png"),
            _distance(t, recs, tracks, out / "distance.png"), _solve_time(recs, out / "solve_time.png")]


def _save(fig: Any, path: Path, dpi: int = 110, tight: bool = True) -> Path:
    import matplotlib.pyplot as plt

    if tight:
        fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def _path_2d(pos: np.ndarray, tracks: Tracks, path: Path) -> Path:
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Ellipse

    fig, ax = plt.subplots(figsize=(10, 5))
    for oid, rows in tracks.items():
        _, m, c, r, _ = rows[-1]
        ax.add_patch(Circle(m, r, color="tab:red", alpha=0.25))
        w, v = np.linalg.eigh(np.asarray(c))
        ang = np.degrees(np.arctan2(v[1, 1], v[0, 1]))
        w = np.sqrt(np.maximum(w, 0.0))
        ax.add_patch(Ellipse(m, 2 * (r + 2 * w[1]), 2 * (r + 2 * w[0]), angle=ang, fill=False, ls="--",
                             color="tab:red"))
        ax.annotate(oid, m, ha="center", va="center", fontsize=8)
    ax.plot(pos[:, 0], pos[:, 1], "tab:blue", label="vehicle")
    ax.set_aspect("equal")
    ax.set_xlabel("x east [m]")
    ax.set_ylabel("y north [m]")
    ax.set_title("path and obstacles (mean, radius + 2 sigma)")
    ax.legend(loc="upper right")
    return _save(fig, path)


def _path_3d(pos: np.ndarray, tracks: Tracks, path: Path) -> Path:
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(8, 6))
    ax3 = fig.add_subplot(projection="3d")
    ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], "tab:blue")
    ztop = max(float(pos[:, 2].max()) * 1.2, 1.0)
    for _oid, rows in tracks.items():
        _, m, _, r, _ = rows[-1]
        aa, zz = np.meshgrid(np.linspace(0, 2 * np.pi, 40), np.linspace(0, ztop, 2))
        ax3.plot_surface(m[0] + r * np.cos(aa), m[1] + r * np.sin(aa), zz, color="tab:red", alpha=0.2)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    return _save(fig, path, dpi=100, tight=False)


def _distance(t: np.ndarray, recs: list[dict[str, Any]], tracks: Tracks, path: Path) -> Path:
    """The true distance to each obstacle (the simulation's truth, when the log has it) with its
    collision steps marked, beside the distance to the estimated centre."""
    import matplotlib.pyplot as plt

    truth: dict[str, list[tuple[float, float, float]]] = {}
    for ti, r in zip(t, recs, strict=True):
        p_xy = np.asarray(r["state"]["pos"][:2], float)
        for tr in r.get("truth", []):
            truth.setdefault(tr["id"], []).append((ti, float(np.linalg.norm(p_xy - np.asarray(tr["pos"], float))),
                                                   float(tr["r"])))
    fig, ax = plt.subplots(figsize=(10, 4.5))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    n_coll = 0
    for i, oid in enumerate(sorted(set(tracks) | set(truth))):
        col = colors[i % len(colors)]
        if oid in truth:
            tt, d, rr = (np.array(v) for v in zip(*truth[oid], strict=True))
            ax.plot(tt, d, color=col, lw=1.2, label=f"{oid} true")
            # collision steps at the MPC step (10 Hz), as the scorer counts them
            hit = np.r_[True, np.diff(np.floor(tt * 10.0)) > 0] & (d < rr)
            n_coll += int(hit.sum())
            if hit.any():
                ax.plot(tt[hit], d[hit], "x", color="k", ms=6, mew=1.5)
        if oid in tracks:
            rows = tracks[oid]
            ax.plot([x[0] for x in rows], [x[4] + x[3] for x in rows], color=col, lw=0.8, ls=":",
                    label=f"{oid} estimate")
    radii = {rows[-1][3] for rows in tracks.values()} | {v[-1][2] for v in truth.values()}
    for radius in radii:
        ax.axhline(radius, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to obstacle centre [m]")
    ax.set_title((f"true distance (solid; x: {n_coll} collision steps at 10 Hz) and to the estimated centre "
                  "(dotted); dashed: r_obs") if truth else
                 "distance to the estimated obstacle centres (the log has no truth); dashed: r_obs", fontsize=9)
    if radii:
        ax.set_ylim(0, max(3 * max(radii), 1.0))
        ax.legend(fontsize=7, ncol=4)
    return _save(fig, path)


def _solve_time(recs: list[dict[str, Any]], path: Path) -> Path:
    import matplotlib.pyplot as plt

    solve = np.array([r["diag"]["solve_ms"] for r in recs if "diag" in r])
    step = np.array([r["diag"].get("step_ms", np.nan) for r in recs if "diag" in r])
    step = step[np.isfinite(step)]
    fig, ax = plt.subplots(figsize=(6, 4))
    title = []
    if len(step):  # logs from before step_ms have only the solver's figure
        ax.hist(step, bins=50, alpha=0.7, label="controller step (constraints, update, solve)")
        title.append(f"step p50 {np.median(step):.2f} / p99 {np.percentile(step, 99):.2f} ms")
    if len(solve):
        ax.hist(solve, bins=50, alpha=0.7, label="QP solve (the solver's own time)")
        title.append(f"solve p50 {np.median(solve):.3f} / p99 {np.percentile(solve, 99):.3f} ms")
        ax.legend(fontsize=8)
    ax.set_title(", ".join(title), fontsize=9)
    ax.set_xlabel("time per control step [ms]")
    return _save(fig, path)
