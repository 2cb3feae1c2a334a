"""mock-vehicle: a PX4 SITL stand-in that integrates the paper's full nonlinear dynamics.

An independent check of the controller: of smpc_offboard it imports the contracts alone (the
scenario format, the event kinds, the config error), so a frame, model, encoding or
mode-number bug in the product is not mirrored. It speaks MAVLink itself (mavlink_io:
pymavlink directly; px4_tables: PX4's numbers). The plant and autopilot are classes that
step with an explicit dt (no clock, no socket).
"""
