"""The dynamic-window baseline: the planner and its compiled period."""
