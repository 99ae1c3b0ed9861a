"""The built-in autopilot that MAVLink clients accept as a PX4: physics, state machine, MAVLink server.

Pure vehicle physics (:mod:`sim.px4.vehicle`) and autopilot logic (:mod:`sim.px4.autopilot`,
:mod:`sim.px4.auto`, :mod:`sim.px4.mission_protocol`) with one MAVLink adapter
(:mod:`sim.px4.mavlink_server`). Never imports the world or the evaluator.
"""
