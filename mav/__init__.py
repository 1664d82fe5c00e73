"""MAVLink, in one place: the only package that imports pymavlink.

``transport`` (URLs, TCP/UDP sockets for both sides, in-memory peers for tests), ``messages`` (generic frames and
builders), ``plane`` (what ArduPlane means: modes, base_mode, the heartbeat, telemetry encoding and decoding,
the GUIDED setpoint commands), ``params`` and ``mission`` (the parameter and mission protocols), ``endpoint``
(the vehicle side: a simulated aircraft served as an ArduPlane), ``link`` (the planner's side: one connection to
a vehicle) and ``station`` (forwarding to a ground station). Everything outside sees ``core.state``'s frozen
dataclasses, never a pymavlink message, except through the forwarding hooks of ``link`` and ``station``.
"""
