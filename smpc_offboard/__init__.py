"""smpc-offboard: a PX4 offboard controller flying a chance-constrained MPC.

Layers (design.md): the pure core (model, chance constraints, QP, controller, tracker,
frames, typed values, scenario/config loading) imports no transport, thread or clock; the
transports (MAVLink link, Zenoh feed) are thin; the daemon ties them together.
"""

__version__ = "0.1.0"
