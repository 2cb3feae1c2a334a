"""Loopback flights for the daemon tests: the launcher the demo uses (tools.loopback), on free ports."""

from tools.loopback import LoopbackFlight as Flight
from tools.loopback import LoopbackPorts

__all__ = ["Flight", "LoopbackPorts"]
