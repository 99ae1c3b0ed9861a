"""The CFC-guided SCA planners: the convex subproblem, its grids and horizons, and the minimum-time planner."""
