import os
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

os.environ.setdefault("MAVLINK20", "1")
ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Under pytest-xdist (`make test` runs two workers), the tests that start real child
    processes run one after another on one worker (`--dist loadgroup`), so two loopback flights
    never share the cores; the pure tests spread over the rest."""
    for item in items:
        if item.get_closest_marker("loopback") or item.path.name in SPAWNING:
            item.add_marker(pytest.mark.xdist_group("processes"))


# test files that start child processes without the loopback marker (the daemon's start-up
# failures; the experiments' real Dask LocalCluster)
SPAWNING = {"test_startup_failures.py", "test_experiments.py"}


@pytest.fixture
def router() -> Iterator[str]:
    """A ROS 2 router child (tools.ros2_router, rmw_zenohd's stand-in) on a free port: its
    endpoint; stopped by pid after the test."""
    from tools.procs import free_tcp_port, start_child

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    child = start_child("ros2-router", "tools.ros2_router", ["--listen", ep])
    try:
        yield ep
    finally:
        child.stop()
