"""The evaluator: the companion's flight loop on a virtual clock, where its flights run, and what they report.

:mod:`sim.evaluation.evaluate` flies; :mod:`sim.evaluation.pool` places flights (in process, local
processes, Dask); :mod:`sim.evaluation.report`, :mod:`sim.evaluation.claims` and
:mod:`sim.evaluation.recorded` turn flights into results.json, figures and stated comparisons;
:mod:`sim.evaluation.speed` is ``corridor bench``.
"""
