"""Benchmark of the whole SMPC control step (constraint build, update, solve) and peer solvers.

    python -m tools.bench_solver [--steps 200] [--json] [--quick] [--no-ipopt]
    python -m tools.bench_solver --markdown docs/bench_solver.jsonl   # the docs' table
    python -m tools.bench_solver --neighbours 15                      # the step in a fleet

For each model (attitude, full), horizon N in {20, 30, 50} and obstacle count in
{0, 3, 10, 30}, a closed-loop-like sequence of states and obstacle predictions is recorded
from the in-process simulator (eq. 3 plant) and replayed through a fresh controller per
solver: DAQP on the condensed QP (the default), OSQP on the sparse QP, and as peers on the
very same QPs Clarabel (interior point) and CasADi + IPOPT (the paper's toolchain; its solver
object built once, parameters updated each step). Times are the controller's whole step for
the project's solvers and the solver call alone for the peers. Every configuration uses the
default move blocking; the N = 30, 10-obstacle ones are also run with an input per stage
(`input_blocks = []`), the full-resolution QP.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from typing import Any

import numpy as np

from smpc_offboard.app.config import controller_for_scenario as config_for
from smpc_offboard.contracts.scenario import ObstacleSpec, load_scenario
from smpc_offboard.contracts.types import ObstaclePrediction, VehiclePlan, VehicleState
from smpc_offboard.core.control.controller import SmpcController, resolve_solver
from smpc_offboard.core.fleet.plans import NeighbourConfig, predict_plans
from smpc_offboard.core.missions import Mission
from smpc_offboard.core.qp import ClarabelBackend, SparseQp, resolve_blocks
from tools.eq3loop import run

DEFAULT: dict[str, Any] = {"model": "attitude", "N": 30, "obstacles": 10}


def _scenario(n_obs: int, seed: int) -> Any:
    sc = load_scenario("scenarios/env1.toml")
    rng = np.random.default_rng(seed)
    obs = []
    for i in range(n_obs):
        x = -30.0 + 80.0 * (i + 0.5) / max(n_obs, 1) + rng.normal(0, 2.0)
        y = 25.0 + rng.choice([-1.0, 1.0]) * rng.uniform(0.5, 12.0)
        obs.append(ObstacleSpec(id=f"b{i}", center_enu_m=(float(x), float(y)), radius_m=float(rng.uniform(1.5, 3.0)),
                                covariance_m2=((0.5, 0.0), (0.0, 0.5))))
    return replace(sc, obstacles=tuple(obs))


def record(model: str, n: int, n_obs: int, steps: int, seed: int = 0) -> tuple[Any, Any, list[Any]]:
    """States and predictions of a closed-loop run (the sequence every solver replays)."""
    sc = _scenario(n_obs, seed)
    cfg = config_for(sc, {"model": model, "horizon": n, "max_obstacles": max(n_obs, 1)})
    seconds = 7.0 + steps / 50.0
    res = run(sc, cfg, seconds, seed, keep_diag=False)
    start = int(7.0 * 50)  # skip the take-off: the sequence flies among the obstacles
    seq = []
    for i in range(start, min(start + steps, len(res.t))):
        p = res.pos[i]
        v = (res.pos[min(i + 1, len(res.t) - 1)] - res.pos[i]) * 50.0
        st = VehicleState(float(res.t[i]), p, v, np.array([1.0, 0.0, 0.0, 0.0]), armed=True)
        preds = [ObstaclePrediction(o.id, o.radius_m, np.tile(o.center_enu_m, (n, 1)),
                                    np.tile(np.asarray(o.covariance_m2), (n, 1, 1))) for o in sc.obstacles]
        seq.append((st, preds))
    return sc, cfg, seq


def neighbour_plans(st: VehicleState, k: int, n: int, dt_s: float, seed: int = 0) -> list[VehiclePlan]:
    """k other vehicles' plans about the vehicle (a ring of 6-20 m, crossing at 2 m/s), 0.2 s old."""
    rng = np.random.default_rng(seed)
    times = dt_s * np.arange(n + 1)
    out = []
    for j in range(k):
        a, r = 2.0 * np.pi * j / max(k, 1), rng.uniform(6.0, 20.0)
        p0 = np.asarray(st.pos_enu_m[:2]) + r * np.array([np.cos(a), np.sin(a)])
        v = 2.0 * np.array([-np.sin(a), np.cos(a)])
        xy = p0 + times[:, None] * v
        pos = np.column_stack([xy, np.full(n + 1, float(st.pos_enu_m[2]))])
        covs = (0.05 + 0.05 * times)[:, None, None] * np.eye(2)
        out.append(VehiclePlan(str(100 + j), st.t - 0.2, times.astype(np.float64), pos, covs, 0.5))
    return out


def replay(sc: Any, cfg: Any, seq: list[Any], solver: str,
           active: list[bool] | None = None, neighbours: int = 0) -> tuple[np.ndarray, list[tuple[Any, ...]]]:
    ctl = SmpcController(replace(cfg, solver=solver), Mission(sc.mission, sc.vehicle.start_enu_m))
    times, qps = [], []
    guide, next_guide = None, -np.inf
    offsets = cfg.mpc_dt_s * np.arange(1, cfg.horizon + 1, dtype=np.float64)
    own = np.tile(0.05 * np.eye(2), (cfg.horizon, 1, 1))
    for st, preds in seq:
        # the guide path is planned outside the tick (the daemon's worker): here too, untimed; the
        # step that follows it is timed
        if st.t >= next_guide and (req := ctl.guide_request(st.t, st, preds)) is not None:
            guide = ctl.plan_guide(req, guide)
            ctl.follow_guide(guide)
            next_guide = st.t + cfg.guide.period_s
        plans = neighbour_plans(st, neighbours, cfg.horizon, cfg.mpc_dt_s) if neighbours else []
        t0 = time.perf_counter()
        if plans:   # as the tick does (app.fleet.FleetSide.neighbours)
            preds = [*preds, *predict_plans(plans, st.t, offsets, NeighbourConfig(), own, st.pos_enu_m)]
        r = ctl.step(st.t, st, preds)
        times.append(time.perf_counter() - t0)
        if not r.diagnostics.ok:
            times[-1] = np.nan
        if active is not None:
            active.append(r.diagnostics.obstacle_rows_active > 0)
        if solver == "osqp":  # keep the sparse QP for the peers (same matrices, same step)
            q = ctl.qp
            assert isinstance(q, SparseQp)
            qps.append((q.P.copy(), q.q.copy(), q.A.copy(), q.l.copy(), q.u.copy()))
    return np.asarray(times) * 1e3, qps


def peer_clarabel(qps: list[tuple[Any, ...]]) -> np.ndarray:
    out = []
    b = ClarabelBackend(tol=1e-8)
    for p, q, a, l, u in qps:
        b.setup(p, q, a, l, u)
        t0 = time.perf_counter()
        s = b.solve()
        out.append((time.perf_counter() - t0) * 1e3 if s.ok else np.nan)
    return np.asarray(out)


def peer_ipopt(qps: list[tuple[Any, ...]]) -> np.ndarray:
    import casadi as ca

    p0, _q0, a0, _l0, _u0 = qps[0]
    n = p0.shape[0]
    pu = p0.tocsc()
    full_p = (pu + pu.T).toarray() - np.diag(pu.diagonal())
    a0 = a0.tocsc()
    sp = ca.Sparsity(a0.shape[0], a0.shape[1], a0.indptr.tolist(), a0.indices.tolist())
    x = ca.SX.sym("x", n)
    qpar = ca.SX.sym("q", n)
    apar = ca.SX.sym("a", a0.nnz)
    amat = ca.SX(sp)
    for i in range(a0.nnz):
        amat.nz[i] = apar[i]
    f = 0.5 * ca.mtimes([x.T, ca.DM(full_p), x]) + ca.dot(qpar, x)
    g = ca.mtimes(amat, x)
    solver = ca.nlpsol("s", "ipopt", {"x": x, "p": ca.vertcat(qpar, apar), "f": f, "g": g},
                       {"ipopt.print_level": 0, "print_time": 0, "ipopt.sb": "yes", "ipopt.tol": 1e-8})
    out = []
    for _p, q, a, l, u in qps:
        lbg, ubg = np.where(np.isfinite(l), l, -1e20), np.where(np.isfinite(u), u, 1e20)
        t0 = time.perf_counter()
        r = solver(p=np.concatenate([q, a.tocsc().data]), lbg=lbg, ubg=ubg)
        out.append((time.perf_counter() - t0) * 1e3)
        del r
    return np.asarray(out)


def stats(ms: np.ndarray) -> tuple[float, float]:
    ok = ms[np.isfinite(ms)]
    if len(ok) == 0:
        return float("nan"), float("nan")
    return float(np.median(ok)), float(np.percentile(ok, 99))


BLOCKS = {"default": None, "none": ()}  # None: the controller's default input_blocks


def run_config(model: str, n: int, k: int, blocks: str, steps: int, ipopt: bool,
               ipopt_steps: int) -> list[dict[str, Any]]:
    sc, cfg, seq = record(model, n, k, steps)
    if BLOCKS[blocks] is not None:
        cfg = replace(cfg, input_blocks=BLOCKS[blocks])
    is_default = (model, n, k, blocks) == (DEFAULT["model"], DEFAULT["N"], DEFAULT["obstacles"], "default")
    auto = resolve_solver(cfg)
    res: dict[str, tuple[float, float]] = {}
    active: list[bool] = []
    daqp_ms, _ = replay(sc, cfg, seq, "daqp", active)
    osqp_ms, qps = replay(sc, cfg, seq, "osqp")
    res["daqp"], res["osqp"] = stats(daqp_ms), stats(osqp_ms)
    res["clarabel"] = stats(peer_clarabel(qps))
    if ipopt:
        res["ipopt"] = stats(peer_ipopt(qps[:ipopt_steps or len(qps)]))
    base = res[auto][0]
    rows = []
    for solver, (med, p99) in res.items():
        row: dict[str, Any] = {
            "model": model, "N": n, "obstacles": k, "solver": solver, "median_ms": round(med, 4),
            "p99_ms": round(p99, 4), "steps": len(seq), "input_blocks": list(resolve_blocks(cfg.input_blocks, n)),
            "steps_with_active_obstacle_rows": round(float(np.mean(active)), 3),
            "ratio_to_auto": round(med / base, 2),
            "what": "whole step" if solver in ("daqp", "osqp") else "solver call"}
        if solver == auto:
            row["auto_choice"] = True  # what solver = "auto" uses for this configuration
        if is_default and solver == auto:
            row["default"] = True
        rows.append(row)
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """The docs' table from the JSON rows: one line per configuration, auto's figures bold."""
    out = ["| model | N | obstacles | inputs | DAQP step p50 / p99 | OSQP step p50 / p99 | Clarabel solve p50 "
           "| IPOPT solve p50 | IPOPT / auto | auto |", "|---|---|---|---|---|---|---|---|---|---|"]
    groups: dict[tuple[Any, ...], dict[str, dict[str, Any]]] = {}
    for r in rows:
        key = (r["model"], r["N"], r["obstacles"], tuple(r.get("input_blocks", ())))
        groups.setdefault(key, {})[r["solver"]] = r
    for (model, n, k, blocks), g in groups.items():
        auto = next(s for s, r in g.items() if r.get("auto_choice"))
        nu = 3 if model == "attitude" else 4
        inputs = f"{len(blocks)} x {nu}" if len(blocks) < n else f"{n} x {nu} (no blocking)"

        def cell(s: str, g: dict[str, dict[str, Any]] = g, auto: str = auto) -> str:
            if s not in g:
                return "-"
            txt = f"{g[s]['median_ms']:.2f} / {g[s]['p99_ms']:.2f}"
            return f"**{txt}**" if s == auto else txt

        ip = g.get("ipopt")
        ip_med = f"{ip['median_ms']:.1f}" if ip else "-"
        ratio = f"{ip['median_ms'] / g[auto]['median_ms']:.1f}" if ip else "-"
        out.append(f"| {model} | {n} | {k} | {inputs} | {cell('daqp')} | {cell('osqp')} | "
                   f"{g['clarabel']['median_ms']:.2f} | {ip_med} | {ratio} | {auto} |")
    return "\n".join(out)


def fleet_step(k: int, steps: int, as_json: bool) -> int:
    """The default step with k neighbours against none, the same sequence, in turn (twice)."""
    sc, cfg, seq = record(DEFAULT["model"], DEFAULT["N"], DEFAULT["obstacles"], steps)
    out: dict[str, list[float]] = {"0": [], str(k): []}
    for _ in range(2):
        for count in (0, k):
            out[str(count)].extend(replay(sc, cfg, seq, "daqp", neighbours=count)[0].tolist())
    row: dict[str, Any] = {"neighbours": k, "obstacles": DEFAULT["obstacles"], "steps": steps}
    for label, ms in out.items():
        med, p99 = stats(np.asarray(ms))
        row[f"median_ms_{label}"], row[f"p99_ms_{label}"] = round(med, 3), round(p99, 3)
    row["median_ratio"] = round(row[f"median_ms_{k}"] / row["median_ms_0"], 2)
    if as_json:
        print(json.dumps(row))
    else:
        print(f"the step (attitude, N=30, 10 obstacles, DAQP), {steps} steps x 2 in turn: "
              f"no neighbours median/p99 {row['median_ms_0']:.3f}/{row['p99_ms_0']:.3f} ms; "
              f"{k} neighbours {row[f'median_ms_{k}']:.3f}/{row[f'p99_ms_{k}']:.3f} ms "
              f"({row['median_ratio']:.2f}x the median)")
    return 0


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="tools.bench_solver", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--json", action="store_true", help="one JSON object per line")
    ap.add_argument("--quick", action="store_true", help="only the default configuration (blocked and not)")
    ap.add_argument("--no-ipopt", action="store_true")
    ap.add_argument("--ipopt-steps", type=int, default=0, help="IPOPT on the first K QPs (default: all)")
    ap.add_argument("--markdown", metavar="JSONL", help="print the table of a saved --json run and exit")
    ap.add_argument("--neighbours", type=int, default=0, metavar="K",
                    help="the default configuration with K other vehicles' plans, against none")
    return ap


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    if a.markdown:
        with open(a.markdown) as fh:
            print(markdown([json.loads(line) for line in fh if line.strip()]))
        return 0
    if a.neighbours:
        return fleet_step(a.neighbours, a.steps, a.json)
    configs: list[tuple[str, int, int, str]] = [(m, n, k, "default") for m in ("attitude", "full")
                                                for n in (20, 30, 50) for k in (0, 3, 10, 30)]
    configs += [(m, 30, 10, "none") for m in ("attitude", "full")]
    if a.quick:
        configs = [(DEFAULT["model"], DEFAULT["N"], DEFAULT["obstacles"], b) for b in ("default", "none")]
    rows = []
    for model, n, k, blocks in configs:
        got = run_config(model, n, k, blocks, a.steps, not a.no_ipopt, a.ipopt_steps)
        rows += got
        if a.json:
            for row in got:
                print(json.dumps(row), flush=True)
        else:
            line = "  ".join(f"{r['solver']}: {r['median_ms']:7.3f}/{r['p99_ms']:7.3f}" for r in got)
            print(f"{model:8s} N={n:2d} obstacles={k:2d} blocks={blocks:7s}  median/p99 ms  {line}", flush=True)
    if not a.json:
        d = [r for r in rows if r.get("default")]
        if d:
            med = d[0]["median_ms"]
            key = (DEFAULT["model"], DEFAULT["N"], DEFAULT["obstacles"], d[0]["input_blocks"])
            peers = {r["solver"]: r["median_ms"] for r in rows
                     if (r["model"], r["N"], r["obstacles"], r["input_blocks"]) == key}
            print(f"\ndefault (attitude, N=30, 10 obstacles, {len(d[0]['input_blocks'])} input blocks, DAQP): "
                  f"median {med:.3f} ms, p99 {d[0]['p99_ms']:.3f} ms")
            for s_, m in peers.items():
                if s_ != "daqp":
                    print(f"  {s_}: median {m:.3f} ms = {m / med:.1f} x the default step")
    return 0


if __name__ == "__main__":
    sys.exit(main())
