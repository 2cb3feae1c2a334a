"""The experiment runner: JSONL resume, local workers, and a real Dask LocalCluster giving the
local run's results for the same seeds."""

from __future__ import annotations

import json
from pathlib import Path

from tools import experiments as ex

SMOKE = ex.experiments()["smoke"]


def _results(path: Path) -> dict[tuple[str, int], dict[str, object]]:
    out = {}
    for line in path.read_text().splitlines():
        if not line.endswith("}"):
            continue  # the torn line
        r = json.loads(line)
        out[(r["key"], r["seed"])] = {k: v for k, v in r.items() if k not in ex.TIMING_KEYS}
    return out


def test_sweep_appends_as_it_goes_and_resumes(tmp_path: Path) -> None:
    path = tmp_path / "smoke.jsonl"
    rows = ex.run(SMOKE, 1, path, workers=1, progress=False)
    assert len(rows) == 2 and len(path.read_text().splitlines()) == 2
    again = ex.run(SMOKE, 1, path, workers=1, progress=False)   # nothing left to do
    assert len(path.read_text().splitlines()) == 2 and again == rows
    with path.open("a") as fh:
        fh.write('{"torn": ')                                     # an interrupted write
    more = ex.run(SMOKE, 2, path, workers=2, progress=False)     # grown by a seed, two processes
    assert len(more) == 4 and len(_results(path)) == 4
    summary = ex.summarize(SMOKE, more)
    assert [r["delta"] for r in summary] == [0.05, 0.15] and all(r["seeds"] == 2 for r in summary)
    for r in summary:
        assert set(r) >= {"collisions_mean", "collisions_ci95", "collision_free_rate", "goal_rate",
                          "min_clearance_m", "time_to_goal_s", "max_speed_m_s", "sim_speed_x"}
        assert r["goal_rate"] == 1.0 and r["collisions_ci95"][0] <= r["collisions_mean"] <= r["collisions_ci95"][1]
    assert "| delta | seeds |" in ex.markdown(SMOKE, summary)


def test_a_dask_local_cluster_gives_the_local_results(tmp_path: Path) -> None:
    from dask import distributed

    local = tmp_path / "local.jsonl"
    ex.run(SMOKE, 2, local, workers=1, progress=False)
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cl:
        assert len(cl.workers) == 2
        remote = tmp_path / "dask.jsonl"
        ex.run(SMOKE, 2, remote, scheduler=cl.scheduler_address, progress=False)
    assert _results(remote) == _results(local) and len(_results(local)) == 4


def test_every_experiment_is_defined_with_distinct_settings() -> None:
    exps = ex.experiments()
    assert {"environments", "covariance-sweep", "tolerance-sweep", "chance-validity", "linearization",
            "tracker-covariance", "crossing", "model"} <= set(exps)
    for e in exps.values():
        keys = [s.key for s in e.settings]
        assert len(set(keys)) == len(keys), e.name
    crossing = ex.crossing(ex.load_scenario(ex.REPO_ROOT / "scenarios/env1.toml"))
    assert all(o.motion == "constant_velocity" and 0.5 <= max(map(abs, o.velocity_enu_m_s)) <= 1.0
               for o in crossing.obstacles)
