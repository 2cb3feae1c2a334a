"""The mock autopilot's events (smpc_offboard.contracts.events): what PX4 would say in STATUSTEXT,
with the fields a test or tool reads. t is the autopilot's own time (s since boot)."""

from __future__ import annotations

from smpc_offboard.contracts.events import kind

MODE = kind("mock.mode", "mode {old} -> {new}{why_text}")
MODE_REFUSED = kind("mock.mode_refused", "mode {mode} refused ({why})", "warning")
ARMING_REFUSED = kind("mock.arming_refused", "arming refused: {why}", "warning")
ARMED = kind("mock.armed", "armed")
DISARM_REFUSED = kind("mock.disarm_refused", "disarm refused: {why}", "warning")
DISARMED = kind("mock.disarmed", "disarmed ({why})")
FAILSAFE = kind("mock.failsafe", "failsafe: {what} ({gap_s:.3f} s without setpoints), COM_OBL_RC_ACT={action}",
                "critical")
LANDED = kind("mock.landed", "landed")
IN_AIR = kind("mock.in_air", "in air")
LINK_LOCKED = kind("mock.link_locked", "{link} link locked onto {host}:{port}")
PARAM_SET = kind("mock.param_set", "param {name} = {value:g}")
EXIT = kind("mock.exit", "exit: t={sim_t:.1f} s, setpoints={setpoints}, lag_events={lag_events}, ignored={ignored}, "
            "received by type={by_type}")
