"""PX4's land detector, as the mock has it: landed after 0.3 s on the ground at low thrust
(or disarmed), in the air once 5 cm up; and the MAV_LANDED_STATE it reports."""

from __future__ import annotations

from .px4_tables import LandedState, Mode

GROUND_TIME_S = 0.3  # on the ground this long before "landed"
AIRBORNE_Z_M = 0.05  # this high above the ground before "in air"


class LandDetector:
    def __init__(self) -> None:
        self.landed = True
        self.state = LandedState.ON_GROUND
        self.grounded_since_s = 0.0  # the autopilot time since which the vehicle sits on the ground

    def restart(self, t: float) -> None:
        """Count the time on the ground from t (at arming: the auto-disarm waits from there)."""
        self.grounded_since_s = t

    def update(self, t: float, on_ground: bool, low_thrust: bool, z_m: float, mode: Mode) -> bool | None:
        """Advance to time t; True when it has just landed, False when it has just taken off."""
        change = None
        if on_ground and low_thrust:
            if not self.landed and t - self.grounded_since_s >= GROUND_TIME_S:
                self.landed = change = True
        else:
            self.grounded_since_s = t
            if self.landed and z_m > AIRBORNE_Z_M:
                self.landed, change = False, False
        if self.landed:
            self.state = LandedState.ON_GROUND
        elif mode is Mode.AUTO_LAND:
            self.state = LandedState.LANDING
        elif mode is Mode.AUTO_TAKEOFF:
            self.state = LandedState.TAKEOFF
        else:
            self.state = LandedState.IN_AIR
        return change

    def on_ground_for(self, t: float) -> float:
        return t - self.grounded_since_s
