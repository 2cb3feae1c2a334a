"""The PX4 parameters the mock has, with PX4's defaults (or the airframe's values where SIH
takes them from the vehicle), readable and writable over MAVLink."""

from __future__ import annotations

from typing import Any

import numpy as np

from .plant import Airframe


class ParamTable(dict[str, float]):
    """PX4's parameters by name; `version` counts the writes, so that values derived from
    them (the inner loops' gain vectors) are rebuilt only after a PARAM_SET or an edit."""

    version = 0

    def __setitem__(self, name: str, value: float) -> None:
        super().__setitem__(name, value)
        self.version += 1

    def update(self, *args: Any, **kwargs: Any) -> None:
        super().update(*args, **kwargs)
        self.version += 1


def default_params(af: Airframe, sysid: int) -> ParamTable:
    return ParamTable({
        "MPC_THR_HOVER": af.hover_command(), "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 0,
        "COM_DISARM_LAND": 2.0, "COM_RCL_EXCEPT": 4, "COM_RC_IN_MODE": 1, "MIS_TAKEOFF_ALT": 2.5,
        "MPC_LAND_SPEED": 0.7, "MPC_XY_VEL_MAX": 5.0, "MPC_Z_VEL_MAX_UP": 2.0,
        "MC_ROLL_P": 6.5, "MC_PITCH_P": 6.5, "MC_YAW_P": 2.8, "MC_YAW_WEIGHT": 0.4,
        "MC_ROLLRATE_P": 0.15, "MC_ROLLRATE_I": 0.2, "MC_ROLLRATE_D": 0.003,
        "MC_PITCHRATE_P": 0.15, "MC_PITCHRATE_I": 0.2, "MC_PITCHRATE_D": 0.003,
        "MC_YAWRATE_P": 0.2, "MC_YAWRATE_I": 0.1, "MC_YAWRATE_D": 0.0,
        "MC_ROLLRATE_MAX": 220.0, "MC_PITCHRATE_MAX": 220.0, "MC_YAWRATE_MAX": 200.0,
        "THR_MDL_FAC": 0.0, "SIH_MASS": af.mass_kg, "SIH_T_MAX": af.rotor_max_thrust_n,
        "SIH_L_ROLL": float(np.max(np.abs(af.rotor_pos_flu_m))), "MAV_SYS_ID": sysid, "MAV_TYPE": 2,
        "SYS_AUTOSTART": 10040,
    })
