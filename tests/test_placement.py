"""Placing the vehicle in the world (app.placement): horizontally from GPS, heights from home.

The link is a fake (a unit test of the logic): what PX4 SIH reports with its default home
height (SIH_LOC_H0 = 489.4 m) against a world anchored at 488.0 m, as the shipped scenarios are.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from smpc_offboard.app.config import DaemonConfig
from smpc_offboard.app.placement import place_vehicle
from smpc_offboard.contracts import geodesy
from smpc_offboard.contracts.events import Event
from tests.fakes import FakeClock

ROOT = Path(__file__).resolve().parents[1]
ANCHOR = (47.397742, 8.545594, 488.0)
# 20 m east, 10 m north of the anchor and 1.4 m above it: the vehicle's EKF origin
ORIGIN_LLA = geodesy.world_enu_to_lla((20.0, 10.0, 1.4), ANCHOR)


class FakeLink:
    def __init__(self, home_local_ned: tuple[float, float, float] | None) -> None:
        self.home = None if home_local_ned is None else (ORIGIN_LLA, home_local_ned)
        self.origin: np.ndarray | None = None

    def request_message(self, mid: int) -> None:
        pass

    def geodetic_reports(self) -> tuple[Any, Any]:
        return ORIGIN_LLA, self.home

    def set_local_origin(self, origin: np.ndarray) -> None:
        self.origin = origin


def _place(heights: str, home: tuple[float, float, float] | None,
           local: tuple[float, float, float] | None = None) -> tuple[np.ndarray, list[Event]]:
    cfg = DaemonConfig(scenario=str(ROOT / "scenarios/env1.toml"))
    cfg = replace(cfg, flight=replace(cfg.flight, world_origin_lla=ANCHOR, heights=heights, local_origin_enu_m=local))
    events: list[Event] = []
    link = FakeLink(home)
    clock = FakeClock(0.0, 0.05, 1.0e9)
    got = place_vehicle(link, cfg, clock, shadow=False, stopped=lambda s: False, emit=events.append)  # type: ignore[arg-type]
    assert link.origin is got
    return got, events


def _fields(events: list[Event], kind: str) -> list[dict[str, Any]]:
    return [e.fields for e in events if e.kind == kind]


def test_heights_come_from_home_so_a_mission_at_10_m_flies_10_m_above_take_off() -> None:
    """GPS puts the EKF origin 1.4 m above the anchor; home is 0.3 m below the EKF origin (NED
    z = +0.3): with heights from home, the origin's height is +0.3, so home is at world height
    0; horizontally GPS's 20 m east, 10 m north either way."""
    got, events = _place("home", (0.0, 0.0, 0.3))
    np.testing.assert_allclose(got, [20.0, 10.0, 0.3], atol=0.01)
    (placed,) = _fields(events, "placed")
    assert placed["source"] == "GPS_GLOBAL_ORIGIN" and placed["heights"] == "HOME_POSITION"


def test_heights_from_the_anchor_keep_what_gps_says() -> None:
    got, events = _place("anchor", (0.0, 0.0, 0.3))
    np.testing.assert_allclose(got, [20.0, 10.0, 1.4], atol=0.01)
    assert _fields(events, "placed")[0]["heights"] == "the anchor"


def test_without_home_the_ekf_origin_is_the_ground() -> None:
    got, events = _place("home", None)
    np.testing.assert_allclose(got, [20.0, 10.0, 0.0], atol=0.01)
    assert _fields(events, "placed")[0]["heights"] == "the EKF origin"


@pytest.mark.parametrize(("heights", "warned"), [("home", False), ("anchor", True)])
def test_a_local_origin_on_the_ground_agrees_with_heights_from_home(heights: str, warned: bool) -> None:
    """The issue's SIH flights gave --local-origin 20,10,0 and were warned on every flight: the
    1.4 m was the anchor's altitude against SIH's. From home they agree."""
    _, events = _place(heights, (0.0, 0.0, 0.0), local=(20.0, 10.0, 0.0))
    assert bool(_fields(events, "placement_disagrees")) is warned
