"""mock-vehicle: a PX4 SITL stand-in that integrates the paper's full nonlinear dynamics.

An independent check of the controller: it imports `smpc_offboard.contracts.scenario` (the file
format) and nothing else of smpc_offboard, so a frame or model bug there is not mirrored.
The plant and autopilot are classes that step with an explicit dt (no clock, no socket).
"""
