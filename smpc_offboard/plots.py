"""Plots of a flight log (matplotlib): 2-D path with obstacles and uncertainty ellipses, a
3-D view, distance to each obstacle against the collision limit (the paper's Fig. 9-14),
and the solve-time histogram."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from .flightlog import read_log


def plot_log(log: Path, out: Path | None = None, scenario: str | None = None) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Ellipse

    recs = [r for r in read_log(log) if "state" in r]
    if not recs:
        raise ValueError(f"{log}: no tick records")
    out = out or log.with_suffix("")
    out.mkdir(parents=True, exist_ok=True)
    t = np.array([r["t"] for r in recs])
    t = t - t[0]
    pos = np.array([r["state"]["pos"] for r in recs])
    tracks: dict[str, list[Any]] = {}
    for ti, r in zip(t, recs, strict=True):
        for tr in r.get("tracks", []):
            tracks.setdefault(tr["id"], []).append((ti, tr["mean"], tr["cov"], tr["r"], tr["clearance"]))
    files = []
    # 2-D path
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
    files.append(out / "path_2d.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # 3-D
    fig = plt.figure(figsize=(8, 6))
    ax3 = fig.add_subplot(projection="3d")
    ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], "tab:blue")
    ztop = max(float(pos[:, 2].max()) * 1.2, 1.0)
    for _oid, rows in tracks.items():
        _, m, _, r, _ = rows[-1]
        a = np.linspace(0, 2 * np.pi, 40)
        z = np.linspace(0, ztop, 2)
        aa, zz = np.meshgrid(a, z)
        ax3.plot_surface(m[0] + r * np.cos(aa), m[1] + r * np.sin(aa), zz, color="tab:red", alpha=0.2)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    files.append(out / "path_3d.png")
    fig.savefig(files[-1], dpi=100)
    plt.close(fig)
    # distance to each obstacle, against the collision limit
    fig, ax = plt.subplots(figsize=(10, 4))
    for oid, rows in tracks.items():
        tt = [x[0] for x in rows]
        ax.plot(tt, [x[4] + x[3] for x in rows], label=f"{oid} (r={rows[-1][3]:g} m)")
    radii = {rows[-1][3] for rows in tracks.values()}
    for r in radii:
        ax.axhline(r, color="k", ls="--", lw=0.8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("distance to obstacle centre [m]")
    ax.set_title("distance to the (estimated) obstacle centres; dashed: collision limit r_obs")
    if tracks:
        ax.set_ylim(0, max(3 * max(radii), 1.0))
        ax.legend(fontsize=7, ncol=4)
    files.append(out / "distance.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    # solve times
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
    files.append(out / "solve_time.png")
    fig.tight_layout()
    fig.savefig(files[-1], dpi=110)
    plt.close(fig)
    return files
