"""The world around the UAV: node and jammer truth, their reports, the radio, and their cadence on a clock.

:mod:`sim.world.world` is pure; :mod:`sim.world.feed` runs it on a clock for the built-in simulator and
for ``corridor world`` (:mod:`sim.world.external`, around a real autopilot). Never imports the autopilot.
"""
