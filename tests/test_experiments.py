"""The experiment runner: settings keyed by a hash of their whole configuration (a changed
setting is flown again under its old label), JSONL resume with torn-line tolerance, local
workers, a real Dask LocalCluster giving the local run's results for the same seeds, and
CI's smoke of the random worlds with its report by cause, cusps and ledger."""

from __future__ import annotations

import json
import math
import re
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from smpc_offboard.contracts.tomlconf import ConfigError
from smpc_offboard.core.control.config import ControllerConfig
from tools import experiment_table as T
from tools import experiments as ex
from tools import worlds

SMOKE = ex.experiment("smoke")


def _results(path: Path) -> dict[tuple[str, int], dict[str, object]]:
    out = {}
    for line in path.read_text().splitlines():
        if not line.endswith("}"):
            continue  # the torn line
        r = json.loads(line)
        out[(r["key"], r["seed"])] = {k: v for k, v in r.items() if k not in ex.TIMING_KEYS}
    return out


def test_a_key_is_a_hash_of_the_whole_configuration() -> None:
    default = SMOKE.settings[0]
    assert re.fullmatch(r"[0-9a-f]{16}", default.key) and default.variant == "default"
    again = ex.experiment("smoke").settings[0]
    assert again.key == default.key and again is not default
    assert replace(default, label=(("variant", "renamed"),)).key == default.key       # a label is not a key
    changed = {"controller": replace(default.controller, mpc_dt_s=0.05),
               "tracker": replace(default.tracker, drift_m2_s=0.003),
               "sim": replace(default.sim, control_hz=40.0),
               "scenario": replace(default.scenario, obstacles=default.scenario.obstacles[:0])}
    keys = {replace(default, **{k: v}).key for k, v in changed.items()}       # type: ignore[arg-type]
    assert len(keys) == 4 and default.key not in keys
    assert replace(default, sim=replace(default.sim, seed=9)).key == default.key   # the seed is the flight's
    rec = default.resolved()
    assert rec["schema"] == ex.SCHEMA and rec["controller"]["risk"]["mode"] == ControllerConfig().risk.mode
    assert rec["scenario"]["scenario"]["name"] == "short" and "seed" not in rec["sim"]


def test_a_bad_override_names_its_key() -> None:
    sc = SMOKE.settings[0].scenario
    with pytest.raises(ConfigError, match="risk.mdoe"):
        ex.resolve((), "x", sc, T.v("typo", {"controller.risk.mdoe": "stage"}), ex.SimOptions())
    with pytest.raises(ConfigError, match="planner.x"):
        ex.resolve((), "x", sc, T.v("bad section", {"planner.x": 1}), ex.SimOptions())


def test_variants_that_resolve_alike_are_one_setting() -> None:
    same = T.v("explicit", {"controller.risk.mode": ControllerConfig().risk.mode})
    plan = T.Plan("two names, one configuration", (T.SHORT,), (T.DEFAULT, same, T.v("stage", T.stage(0.1))), seeds=1)
    exp = ex.build("merged", plan)
    assert [s.variant for s in exp.settings] == ["default = explicit", "stage"]
    assert len(ex.select(exp, ["variant=explicit"]).settings) == 1


def test_sweep_appends_as_it_goes_and_resumes(tmp_path: Path) -> None:
    path = tmp_path / "smoke.jsonl"
    rows = ex.run(SMOKE, 1, path, workers=1, progress=False)
    assert len(rows) == 2 and len(path.read_text().splitlines()) == 2
    assert {r["commit"] for r in rows} != {None} and [r["variant"] for r in rows] == ["default", "stage 0.15"]
    assert rows[1]["overrides"] == {"controller.risk.mode": "stage", "controller.risk.delta": 0.15}
    configs = [json.loads(line) for line in ex.configs_path(path).read_text().splitlines()]
    assert [c["key"] for c in configs] == [s.key for s in SMOKE.settings]
    assert configs[1]["controller"]["risk"]["delta"] == 0.15
    again = ex.run(SMOKE, 1, path, workers=1, progress=False)   # nothing left to do
    assert len(path.read_text().splitlines()) == 2 and again == rows
    with path.open("a") as fh:
        fh.write('{"torn": ')                                     # an interrupted write
    more = ex.run(SMOKE, 2, path, workers=2, progress=False)     # grown by a seed, two processes
    assert len(more) == 4 and len(_results(path)) == 4
    summary = ex.experiment_report.summarize(SMOKE, more)
    assert [r["variant"] for r in summary] == ["default", "stage 0.15"] and all(r["seeds"] == 2 for r in summary)
    for r in summary:
        assert r["goal_rate"] == 1.0 and r["collisions_ci95"][0] <= r["collisions_mean"] <= r["collisions_ci95"][1]
    assert "ledger" in summary[0] and "ledger" not in summary[1]      # the default's risk is the flight's
    text = ex.experiment_report.markdown(SMOKE, summary)
    assert "| variant | delta | seeds |" in text
    assert "\n| default | 2 | " in text.split("The ledger")[1]     # the ledger of the default only


def test_a_changed_setting_is_flown_again_under_its_old_label(tmp_path: Path) -> None:
    path = tmp_path / "smoke.jsonl"
    first = ex.run(SMOKE, 1, path, workers=1, progress=False)
    plan = T.PLANS["smoke"]
    edited = replace(plan, variants=(T.v("default", {"controller.risk.per_flight": 0.02}), *plan.variants[1:]))
    exp = ex.build("smoke", edited)
    assert [s.variant for s in exp.settings] == [s.variant for s in SMOKE.settings]      # the same labels
    assert exp.settings[0].key != SMOKE.settings[0].key and exp.settings[1].key == SMOKE.settings[1].key
    rows = ex.run(exp, 1, path, workers=1, progress=False)
    lines = path.read_text().splitlines()
    assert len(lines) == 3                                        # only the changed setting flew again
    assert json.loads(lines[-1])["key"] == exp.settings[0].key and rows[1] == first[1]
    assert [r["key"] for r in rows] == [s.key for s in exp.settings]
    rec = ex.recorded(exp, path)
    assert rec.undefined == 1 and {r["key"] for r in rec.results} == {s.key for s in exp.settings}
    assert rec.at_code == 2 and rec.freshness().startswith("All 2 flights flown at the code of now")


def test_a_result_flown_at_other_code_is_flown_again_and_said_to_be_old(tmp_path: Path,
                                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / "smoke.jsonl"
    first = ex.run(SMOKE, 1, path, workers=1, progress=False)
    assert {r["code"] for r in first} == {ex.code_digest()}
    monkeypatch.setattr(ex, "code_digest", lambda: "0123456789abcdef")       # the code changed since
    rec = ex.recorded(SMOKE, path)
    assert rec.at_code == 0 and len(rec.results) == 2
    assert rec.freshness().startswith("**2 of 2 flights were flown at older code** (commits ")
    again = ex.run(SMOKE, 1, path, workers=1, progress=False)
    assert len(path.read_text().splitlines()) == 4 and {r["code"] for r in again} == {"0123456789abcdef"}
    rec = ex.recorded(SMOKE, path)
    assert rec.at_code == 2 and [r["code"] for r in rec.results] == ["0123456789abcdef"] * 2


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
    assert {"environments", "covariance-sweep", "tolerance-sweep", "tolerance-sweep-fixed", "chance-validity",
            "linearization", "tracker-covariance", "crossing", "model", "risk-time", "risk-headline",
            "random-worlds", "smoke-worlds"} <= set(exps)
    for e in exps.values():
        keys = [s.key for s in e.settings]
        labels = [s.label for s in e.settings]
        assert len(set(keys)) == len(keys) and len(set(labels)) == len(labels), e.name
        assert all(s.variant == "default" or s.overrides or " = " in s.variant for s in e.settings), e.name
    rw = exps["random-worlds"]
    assert {dict(s.label)["world"] for s in rw.settings} == set(range(1, 201)) and rw.seeds == 3
    small = ex.experiment("random-worlds", 4)
    assert {dict(s.label)["world"] for s in small.settings} == {1, 2, 3, 4}
    assert small.settings[0].sim.seconds == ex.worlds.time_limit_s(small.settings[0].scenario)
    crossing = exps["crossing"].settings[0].scenario
    assert all(o.motion == "constant_velocity" and 0.5 <= max(map(abs, o.velocity_enu_m_s)) <= 1.0
               for o in crossing.obstacles)


def test_the_random_worlds_smoke_and_its_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """CI's smoke sweep of the generated worlds: three short worlds, one seed, and the report
    by cause, the missed goals, the cusps and the ledger from what they recorded."""
    exp = ex.experiment("smoke-worlds")
    path = tmp_path / "smoke-worlds.jsonl"
    flights = ex.run(exp, 1, path, workers=2, progress=False)
    assert len(flights) == 3 and {f["world"] for f in flights} == {f"tools.worlds seed {i}" for i in (1, 2, 3)}
    for f in flights:
        steps = sum(c["steps"] for c in f["causes"])
        assert steps >= f["collisions"] and (steps > 0) == (f["collisions"] > 0)
        assert f["depth_max_m"] == pytest.approx(max(0.0, -f["min_clearance_m"]), abs=2e-3)
        assert f["cusps"]["excess"] == f["cusps"]["reversals"] - f["cusps"]["passed"]
        if f["goal_reached"]:   # the daemon's procedure ends a flight at its goal: mission complete, exit 0
            assert f["end"]["reason"] == "mission complete" and f["end"]["exit_code"] == 0
        else:                   # else the simulator's time limit, or the procedure's hold with its reason
            assert f["end"]["reason"] == "time limit" or f["end"]["exit_code"] == 4
        assert f["goal_clear_at_end"]
    (row,) = ex.experiment_report.summarize(exp, flights)
    assert row["seeds"] == 3 and row["settings"] == 3
    by_motion = {c["kind"]: c for c in row["by_motion"]}
    assert set(by_motion) == set(ex.experiment_report.MOTIONS)
    assert sum(c["steps"] for c in by_motion.values()) == sum(c["steps"] for f in flights for c in f["causes"])
    assert sum(c["steps"] for c in row["by_place"]) == sum(c["steps"] for c in by_motion.values())
    assert sum(row["cusps"]["excess_hist"].values()) == 3
    assert row["ledger"]["flights"] == 3 and row["ledger"]["verdict"] in ("inside", "under", "over")
    assert len(row["missed_goals"]) == sum(not f["goal_reached"] for f in flights)
    nominal = {s.key: worlds.nominal_time_s(s.scenario) for s in exp.settings}
    ratios = sorted(f["goal_time_s"] / nominal[f["key"]] for f in flights if f["goal_reached"])
    assert ratios and row["time_ratio_median"] == pytest.approx(float(np.median(ratios)), abs=1e-3)
    assert 1.0 < row["time_ratio_median"] < 3.0   # the take-off's acceleration and the goal's approach cost time
    text = ex.experiment_report.markdown(exp, [row])
    for heading in ("by the obstacle's motion", "by the place on the mission", "Goals missed", "cusps", "ledger",
                    "time / nominal"):
        assert heading in text
    png = tmp_path / "smoke-worlds.png"
    capsys.readouterr()
    assert ex.main(["smoke-worlds", "--out", str(tmp_path), "--markdown", "--plot", str(png)]) == 0
    out = capsys.readouterr().out.strip()
    assert png.stat().st_size > 10_000 and out.startswith(text)                      # from the JSONL, as it was
    assert out.endswith(f"All 3 flights flown at the code of now (tools.code_digest {ex.code_digest()}).")


def test_results_doc_refreshes_keeps_and_names(tmp_path: Path) -> None:
    from tools import results_doc

    (tmp_path / "results").mkdir()
    doc = tmp_path / "results.md"
    doc.write_text("intro\n<!-- table:a -->\nold a\n<!-- end -->\nwords\n<!-- table:b -->\nold b\n<!-- end -->\n")
    (tmp_path / "results" / "a.md").write_text("| new a |\n")
    (tmp_path / "results" / "c.md").write_text("| new c |\n")
    done, kept, homeless = results_doc.refresh(doc)
    assert (done, kept, homeless) == (["a"], ["b"], ["c"])
    assert doc.read_text() == ("intro\n<!-- table:a -->\n| new a |\n<!-- end -->\nwords\n<!-- table:b -->\nold b\n"
                               "<!-- end -->\n")


def test_the_fleet_smoke_and_its_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """CI's smoke of the fleet experiments: two vehicles head on (plans 300 ms late, 20 % lost)
    and each alone, one seed, through tools.fleet_sim; the report pairs each vehicle with its
    solo flight of the same seed for the time ratio. A fleet override outside a fleet plan is
    refused, naming its key."""
    exp = ex.experiment("fleet-smoke")
    assert exp.fleet and all(s.fleet is not None for s in exp.settings)
    assert len({s.key for s in exp.settings}) == 2
    flights = ex.run(exp, 1, tmp_path / "fleet-smoke.jsonl", workers=2, progress=False)
    assert len(flights) == 2
    pair, solo = (next(f for f in flights if f["variant"] == n) for n in ("2 vehicles", "2 solo"))
    assert pair["vv_collisions"] == 0 and pair["goals"] == 2 and pair["min_separation_m"] > 1.0
    assert pair["network"]["sent"] > 0 and solo["network"]["sent"] == 0
    rows = {r["variant"]: r for r in ex.fleet_report.summarize(exp, flights)}
    r = rows["2 vehicles"]
    assert r["vv_collisions_mean"] == 0 and r["vv_collisions_ci95"][1] == pytest.approx(3.689, abs=1e-3)
    ratios = [a["goal_time_s"] / b["goal_time_s"] for a, b in zip(pair["per_vehicle"], solo["per_vehicle"])]
    assert r["time_ratio_max"] == pytest.approx(max(ratios), abs=1e-3) and 0.7 < r["time_ratio_max"] < 1.5
    assert "time_ratio_median" not in rows["2 solo"]
    capsys.readouterr()
    assert ex.main(["fleet-smoke", "--out", str(tmp_path), "--markdown"]) == 0
    text = capsys.readouterr().out
    assert "vehicle-vehicle collision steps/flight" in text and "| 2 vehicles | 2 | 0.3 | 0.2 |" in text
    with pytest.raises(ConfigError, match="fleet.vehicles"):
        ex.resolve((), "w", exp.settings[0].scenario, T.v("x", {"fleet.vehicles": 2}), ex.SimOptions())


def test_a_flight_that_passed_the_goal_without_finishing_did_not_reach_it() -> None:
    """Scored within the goal's sphere but never declared by the procedure (it held beside a
    covered goal): no goal, and the time to goal is the finished flight's alone."""
    from tools.experiment_report import figures
    base = {"collisions": 0, "min_clearance_m": 1.0, "max_speed_m_s": 3.0, "boundary_ticks": 0, "sim_speed_x": 20.0}
    rs = [{**base, "goal_reached": True, "goal_time_s": 30.0}, {**base, "goal_reached": True, "goal_time_s": None},
          {**base, "goal_reached": False, "goal_time_s": None}]
    f = figures(rs)
    assert f["goal_rate"] == pytest.approx(1 / 3, abs=1e-3) and f["time_to_goal_s"] == 30.0



def test_the_shortest_way_round_a_disk_is_tangent_arc_tangent() -> None:
    """A 20 m leg at 2 m/s, climbed to 5 m at 1.5 m/s, with a disk of radius 5 (its own 4.5 m and
    r_safe 0.5) in the middle: two tangents of sqrt(100 - 25) and an arc of 5 (pi - 2 acos 0.5);
    24 sides stand for the circle (within 1 %). Without the disk, the nominal time."""
    from smpc_offboard.contracts.scenario import MissionSpec, ObstacleSpec, Scenario, ScenarioInfo, VehicleSpec

    mission = MissionSpec(kind="waypoints", waypoints_enu_m=((0.0, 0.0, 5.0), (20.0, 0.0, 5.0)), speed_m_s=2.0,
                          takeoff_speed_m_s=1.5)
    clear = Scenario(scenario=ScenarioInfo(name="leg"), vehicle=VehicleSpec(start_enu_m=(0.0, 0.0, 0.0)),
                     mission=mission)
    assert ex.experiment_report.shortest_way_s(clear, 0.5) == pytest.approx(worlds.nominal_time_s(clear))
    blocked = replace(clear, obstacles=(ObstacleSpec(id="o", center_enu_m=(10.0, 0.0), radius_m=4.5,
                                                     motion="static"),))
    way = 2.0 * math.sqrt(75.0) + 5.0 * (math.pi - 2.0 * math.acos(0.5))
    got = ex.experiment_report.shortest_way_s(blocked, 0.5)
    assert got == pytest.approx(5.0 / 1.5 + way / 2.0, rel=0.01) and got > 5.0 / 1.5 + way / 2.0
