"""Loopback flights for the daemon tests: the launcher the demo uses (tools.loopback), on free ports."""

from tools.loopback import LoopbackFlight, LoopbackPorts

__all__ = ["LoopbackFlight", "LoopbackPorts"]
