"""The grids the SCA planners search on: the coarse grid, the long grid of long plans, the paper's grid."""

from __future__ import annotations

from companion.planning.sca.convex import ScaConfig

#: The coarse grid: 1 s intervals checked at ends and midpoints. Margins cover
#: what can happen between check points: speed a·h/16, chord sagitta (a·(h/2)²/8
#: = 0.16 m at 5 m/s², for the altitude band and the geofence alike), the
#: quadrature of the data sum.
FAST_GRID = ScaConfig(
    interval_slots=10,
    midpoints=True,
    speed_margin_m_s=0.35,
    obstacle_margin_m=0.8,
    altitude_margin_m=0.25,
    fence_margin_m=0.25,
    rate_margin=0.03,
    data_margin=0.02,
    max_iterations=8,
)
#: The long grid (see :data:`companion.planning.sca.planner.LONG_GRID_AFTER_S`): 2 s intervals, checked at ends
#: and midpoints, 1 s apart. The same
#: margins for h = 2 s: speed a·h/16 = 0.63 m/s, sagitta a·(h/2)²/8 = 0.63 m; an obstacle's circle of the least
#: radius the random missions draw with the safety distance (25 m) lies up to 3.4 m inside a 25 m chord between check
#: points at full speed (0.8 m for 12.5 m on the 1 s grid), 4.0 m with the sagitta; the rate and data sums on half
#: as many points. The plans are verified on the slot grid all the same: a margin only spares failed checks.
LONG_GRID = ScaConfig(
    interval_slots=20,
    midpoints=True,
    speed_margin_m_s=0.7,
    obstacle_margin_m=4.0,
    altitude_margin_m=0.7,
    fence_margin_m=0.7,
    rate_margin=0.05,
    data_margin=0.04,
    max_iterations=8,
)
#: The paper's grid: one interval per slot, every slot checked, no margins needed.
PAPER_GRID = ScaConfig(interval_slots=1, midpoints=False, max_iterations=4)
