"""The daemon with [ros2] enabled says at once, exit 2 and no traceback, what it lacks: the
`ros2` extra (rosbags) or a ROS 2 router to connect to; and a config that cannot work is
refused by its key."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tools.procs import free_tcp_port

pytestmark = pytest.mark.loopback   # child processes
ROOT = Path(__file__).resolve().parents[1]
# run the daemon's CLI with the given modules made unimportable
RUN = "import sys\nfor m in sys.argv[1].split(','):\n    sys.modules[m] = None\n" \
      "from smpc_offboard.app.cli import main\nsys.exit(main(sys.argv[2:]))"


@pytest.mark.parametrize(("blocked", "extra", "said"), [
    ("rosbags", [], "the ROS 2 bridge needs rosbags: pip install 'smpc-offboard[ros2]'"),
    ("xxhash", [], "the ROS 2 bridge needs xxhash"),
    ("nothing", [], "ros2: cannot reach the ROS 2 router at tcp/127.0.0.1:{router}"),
    ("nothing", ["--zenoh-listen", "tcp/127.0.0.1:{router}"], "zenoh.listen: tcp/127.0.0.1:{router} is ros2.router"),
    ("nothing", ["--no-zenoh"], "ros2.enabled: needs zenoh.enabled"),
])
def test_ros2_startup_failures_exit_2(blocked: str, extra: list[str], said: str, tmp_path: Path) -> None:
    router, native = free_tcp_port(), free_tcp_port()
    args = ["run", "--scenario", "scenarios/short.toml", "--connection", "udpin:127.0.0.1:0",
            "--log", str(tmp_path / "x.mcap"), "--zenoh-listen", f"tcp/127.0.0.1:{native}",
            "--set", "ros2.enabled=true", "--set", f"ros2.router=tcp/127.0.0.1:{router}",
            "--set", "ros2.connect_timeout_s=1.0", *(a.format(router=router) for a in extra)]
    p = subprocess.run([sys.executable, "-c", RUN, blocked, *args], cwd=ROOT, capture_output=True, text=True,
                       timeout=90)
    assert p.returncode == 2, p.stderr[-1500:]
    assert said.format(router=router) in p.stderr and "Traceback" not in p.stderr, p.stderr[-1500:]
