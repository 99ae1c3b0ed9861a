"""Campaigns over many missions, each flight through the evaluator: Monte Carlo and perception tolerance.

:mod:`sim.campaigns.montecarlo` draws missions, :mod:`sim.campaigns.screen` labels the infeasible ones
independently of the planner, :mod:`sim.campaigns.campaign` flies and aggregates them, and
:mod:`sim.campaigns.perception` sweeps report noise, dropout and rate.
"""
