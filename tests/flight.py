"""Loopback flights for the daemon tests: mock + daemon + publisher on free ports."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from smpc_offboard.missions import Mission
from smpc_offboard.scenario import load_scenario
from tools.procs import Child, Children, free_ports, free_tcp_port, start_child
from tools.scoring import Score, read_vehicle_truth, score

ROOT = Path(__file__).resolve().parents[1]


@dataclass
class Flight:
    tmp: Path
    scenario: str = "scenarios/short.toml"
    mock_args: list[str] = field(default_factory=list)
    daemon_args: list[str] = field(default_factory=list)
    publisher_args: list[str] = field(default_factory=list)
    start_daemon: bool = True
    start_publisher: bool = True
    kids: Children = field(default_factory=Children)
    mock: Child | None = None
    daemon: Child | None = None
    publisher: Child | None = None

    def __post_init__(self) -> None:
        self.off_local, self.off_remote, self.gcs_local, self.gcs_remote = free_ports(4)
        self.zport = free_tcp_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        self.vt, self.ot, self.log = self.tmp / "vehicle.csv", self.tmp / "obstacles.csv", self.tmp / "flight.mcap"

    def __enter__(self) -> Flight:
        self.t0 = time.monotonic()
        self.mock = self.kids.add(start_child("mock", "mock_vehicle", [
            "--scenario", self.scenario, "--truth-log", str(self.vt),
            "--offboard-local-port", str(self.off_local), "--offboard-remote-port", str(self.off_remote),
            "--gcs-local-port", str(self.gcs_local), "--gcs-remote-port", str(self.gcs_remote), *self.mock_args]))
        if self.start_daemon:
            self.start_the_daemon()
        if self.start_publisher:
            self.publisher = self.kids.add(start_child("publisher", "tools.obstacle_publisher", [
                "--scenario", self.scenario, "--connect", self.endpoint, "--truth-log", str(self.ot),
                "--summary-every", "0", *self.publisher_args]))
        return self

    def start_the_daemon(self) -> None:
        self.daemon = self.kids.add(start_child("daemon", "smpc_offboard", [
            "run", "--scenario", self.scenario, "--connection", f"udpin:127.0.0.1:{self.off_remote}",
            "--zenoh-listen", self.endpoint, "--log", str(self.log), *self.daemon_args]))

    def __exit__(self, *exc: object) -> None:
        self.kids.stop_all()

    def wait_daemon_exit(self, timeout_s: float) -> int:
        assert self.daemon is not None
        deadline = time.monotonic() + timeout_s
        while self.daemon.proc.poll() is None:
            if time.monotonic() > deadline:
                raise TimeoutError(f"daemon still running after {timeout_s} s:\n{self.daemon.output()[-3000:]}")
            time.sleep(0.1)
        return int(self.daemon.proc.returncode)

    def mock_event_time(self, text: str, timeout_s: float) -> float:
        """Seconds since the flight started at which the mock logged a line with the text."""
        assert self.mock is not None
        self.mock.wait_for(text, timeout_s)
        return time.monotonic() - self.t0

    def truth(self) -> dict[str, np.ndarray]:
        return read_vehicle_truth(self.vt)

    def score(self) -> Score:
        sc = load_scenario(ROOT / self.scenario if not Path(self.scenario).is_absolute() else self.scenario)
        goal = Mission(sc.mission, np.asarray(sc.vehicle.start_enu_m)).goal_enu_m
        return score(self.vt, self.ot, goal, sc.mission.goal_tolerance_m)
