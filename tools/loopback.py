"""One loopback flight: the mock vehicle, the daemon and the obstacle publisher as child
processes on their own ports (real MAVLink over UDP, real Zenoh), each awaited by its READY
line and stopped by pid. The demo (tools.demo) and the loopback tests both launch it here.

Ports: `LoopbackPorts.free()` picks free ones (tests); `LoopbackPorts.px4_defaults()` is PX4
SITL's (14580 -> 14540, 18570 -> 14550) and zenoh 7447; `LoopbackPorts.at(P)` puts them at
P (mock offboard), P+1 (daemon), P+2 (mock GCS), P+3 (GCS), P+4 (zenoh), P+5 (ROS 2 router).
With `ros2=True` the obstacles come from ROS 2 alone: a router stands in for rmw_zenohd (at
7447 with PX4's defaults, where the daemon's native peer then moves to 7448), the ROS 2
publisher (tools.ros2_publisher) sends Detection3DArray to the daemon's bridge, and no native
detection is sent.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from smpc_offboard.contracts.events import Event
from smpc_offboard.contracts.scenario import load_scenario
from smpc_offboard.core.missions import Mission
from tools.procs import REPO_ROOT, Child, Children, free_ports, spawn_child, start_child
from tools.scoring import Score, read_vehicle_truth, score


@dataclass(frozen=True)
class LoopbackPorts:
    off_local: int
    off_remote: int
    gcs_local: int
    gcs_remote: int
    zenoh: int
    ros2_router: int = 0

    @staticmethod
    def free() -> LoopbackPorts:
        udp = free_ports(4)
        tcp = free_ports(2, "tcp")
        return LoopbackPorts(udp[0], udp[1], udp[2], udp[3], tcp[0], tcp[1])

    @staticmethod
    def px4_defaults(ros2: bool = False) -> LoopbackPorts:
        """PX4 SITL's and zenoh's; with ROS 2 the router has 7447 (rmw_zenohd's) and the
        daemon's native peer 7448."""
        return LoopbackPorts(14580, 14540, 18570, 14550, 7448, 7447) if ros2 else \
            LoopbackPorts(14580, 14540, 18570, 14550, 7447, 7448)

    @staticmethod
    def at(base: int) -> LoopbackPorts:
        return LoopbackPorts(base, base + 1, base + 2, base + 3, base + 4, base + 5)

    @property
    def endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.zenoh}"

    @property
    def router_endpoint(self) -> str:
        return f"tcp/127.0.0.1:{self.ros2_router}"


@dataclass
class LoopbackFlight:
    out: Path
    scenario: str = "scenarios/short.toml"
    seed: int | None = None
    ports: LoopbackPorts = field(default_factory=LoopbackPorts.free)
    mock_args: list[str] = field(default_factory=list)
    daemon_args: list[str] = field(default_factory=list)
    publisher_args: list[str] = field(default_factory=list)
    relay_args: list[str] | None = None   # a tools.udp_relay between the mock and the daemon, with these faults
    start_daemon: bool = True
    start_publisher: bool = True
    echo_daemon: bool = False
    ros2: bool = False                    # obstacles from ROS 2 alone (see above)
    kids: Children = field(default_factory=Children)
    mock: Child | None = None
    daemon: Child | None = None
    publisher: Child | None = None
    relay: Child | None = None
    router: Child | None = None

    def __post_init__(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        self.vt, self.ot, self.log = self.out / "vehicle_truth.csv", self.out / "obstacle_truth.csv", \
            self.out / "flight.mcap"
        for f in (self.vt, self.ot, self.log):
            f.unlink(missing_ok=True)
        self.t0 = time.monotonic()

    @property
    def endpoint(self) -> str:
        return self.ports.endpoint

    @property
    def off_remote(self) -> int:
        return self.ports.off_remote

    @property
    def gcs_remote(self) -> int:
        return self.ports.gcs_remote

    def _seed(self) -> list[str]:
        return [] if self.seed is None else ["--seed", str(self.seed)]

    def __enter__(self) -> LoopbackFlight:
        """Start the children (the mock, a relay and the daemon together, since the daemon waits
        for the vehicle's heartbeat whenever it comes; then the publisher, whose READY waits for
        the daemon's zenoh peer); a failed start stops them all."""
        p = self.ports
        self.t0 = time.monotonic()
        # with a relay, the mock sends to the relay, which forwards to the daemon's port
        mock_to = p.off_remote if self.relay_args is None else free_ports(1)[0]
        try:
            if self.ros2:   # the graph's router first: the daemon's bridge is its client from the start
                self.router = self.kids.add(start_child("ros2-router", "tools.ros2_router", [
                    "--listen", p.router_endpoint]))
            self.mock = self.kids.add(spawn_child("mock-vehicle", "mock_vehicle", [
                "--scenario", self.scenario, "--truth-log", str(self.vt), *self._seed(),
                "--offboard-local-port", str(p.off_local), "--offboard-remote-port", str(mock_to),
                "--gcs-local-port", str(p.gcs_local), "--gcs-remote-port", str(p.gcs_remote), *self.mock_args]))
            if self.relay_args is not None:
                self.relay = self.kids.add(spawn_child("udp-relay", "tools.udp_relay", [
                    "--listen", str(mock_to), "--daemon", f"127.0.0.1:{p.off_remote}", *self._seed(),
                    *self.relay_args]))
            if self.start_daemon:
                self.daemon = self.kids.add(self._spawn_daemon())
            for child in (self.mock, self.relay, self.daemon):
                if child is not None:
                    child.wait_ready()
            if self.start_publisher:
                self.start_the_publisher()
        except BaseException:
            self.kids.stop_all()
            raise
        return self

    def _spawn_daemon(self) -> Child:
        # the publisher's cylinders are boxes of 2r x 2r: their inscribed circle is the cylinder
        ros2 = ["--set", "ros2.enabled=true", "--set", f"ros2.router={self.ports.router_endpoint}",
                "--set", "ros2.footprint=inscribed"] if self.ros2 else []
        return spawn_child("smpc-offboard", "smpc_offboard", [
            "run", "--scenario", self.scenario, "--connection", f"udpin:127.0.0.1:{self.ports.off_remote}",
            "--zenoh-listen", self.endpoint, "--log", str(self.log), *ros2, *self.daemon_args],
            echo=self.echo_daemon)

    def start_the_daemon(self) -> None:
        self.daemon = self.kids.add(self._spawn_daemon()).wait_ready()

    def start_the_publisher(self) -> None:
        """Started after the daemon: its READY waits for the daemon's zenoh peer (or the router)."""
        if self.ros2:
            self.publisher = self.kids.add(start_child("ros2-publisher", "tools.ros2_publisher", [
                "--scenario", self.scenario, "--router", self.ports.router_endpoint, "--truth-log", str(self.ot),
                *self._seed(), *self.publisher_args]))
            return
        self.publisher = self.kids.add(start_child("obstacle-publisher", "tools.obstacle_publisher", [
            "--scenario", self.scenario, "--connect", self.endpoint, "--truth-log", str(self.ot),
            "--summary-every", "0", *self._seed(), *self.publisher_args]))

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def stop(self) -> dict[str, int]:
        """Stop every child (reverse order, SIGTERM then SIGKILL); their exit codes."""
        return self.kids.stop_all()

    def wait_daemon_exit(self, timeout_s: float) -> int:
        """The daemon's exit code; TimeoutError (a failure, never a skip) if it runs on."""
        assert self.daemon is not None
        try:
            return int(self.daemon.proc.wait(timeout_s))
        except Exception as e:
            raise TimeoutError(f"daemon still running after {timeout_s} s:\n{self.daemon.output()[-3000:]}") from e

    def mock_event_time(self, kind: str, timeout_s: float, where: object = None) -> float:
        """Seconds since the flight started at which the mock's event of this kind arrived."""
        assert self.mock is not None
        self.mock.wait_event(kind, timeout_s, where)  # type: ignore[arg-type]
        return time.monotonic() - self.t0

    def summary(self) -> Event | None:
        """The daemon's summary event (after it exited)."""
        assert self.daemon is not None
        evs = self.daemon.events("summary")
        return evs[-1] if evs else None

    def truth(self) -> dict[str, np.ndarray]:
        return read_vehicle_truth(self.vt)

    def goal_enu_m(self) -> np.ndarray:
        sc = load_scenario(self.scenario_path)
        return Mission(sc.mission, np.asarray(sc.vehicle.start_enu_m)).goal_enu_m

    @property
    def scenario_path(self) -> Path:
        p = Path(self.scenario)
        return p if p.is_absolute() else REPO_ROOT / p

    def score(self) -> Score:
        sc = load_scenario(self.scenario_path)
        return score(self.vt, self.ot, self.goal_enu_m(), sc.mission.goal_tolerance_m)
