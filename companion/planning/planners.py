"""The planners: the plug-in boundary :class:`Planner`, the planner kinds and :func:`make_planner`.

Every planner the companion, the evaluator and the campaigns fly is made here by its name
(:class:`PlannerKind`): the CFC-guided SCA planners (:mod:`companion.planning.sca.planner`) on their grids
(:mod:`companion.planning.sca.grids`), and the dynamic-window baseline (:mod:`companion.planning.dwa.planner`).
"""

from __future__ import annotations

import enum
from typing import Protocol, runtime_checkable

from companion.model.mission import Mission
from companion.planning.plan import Plan
from companion.planning.sca.grids import FAST_GRID, LONG_GRID, PAPER_GRID
from companion.planning.sca.planner import CfcScaPlanner
from companion.planning.scene import PlanRequest


class PlannerError(RuntimeError):
    """A planner cannot be built for this mission."""


@runtime_checkable
class Planner(Protocol):
    """Plans from a request; replans warm-started from its previous plan."""

    name: str

    def plan(self, req: PlanRequest) -> Plan:
        """A plan from ``req.start`` at ``req.t0_s``, or one whose status says it failed."""
        ...

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        """A new plan from ``req`` warm-started from ``previous`` (same planner)."""
        ...


def cold_replan(planner: Planner, req: PlanRequest, previous: Plan | None = None) -> Plan:
    """A cold replan in flight from any planner: its ``plan_cold`` where it has one, given ``previous`` (the plan
    it would replace: one short of data can still beat it), else its ``plan``."""
    return planner.plan_cold(req, previous) if hasattr(planner, "plan_cold") else planner.plan(req)


class PlannerKind(enum.StrEnum):
    """The planners, by the name the command line, mission files and results use."""

    CFC_SCA = "cfc-sca"  # CFC initial path, minimum-time SCA on the coarse grid, polished on the paper's
    CFC_SCA_FAST = "cfc-sca-fast"  # the same on the coarse grid only: the companion's default
    ASTAR_SCA = "astar-sca"  # the A* initial path instead of the corridor
    DWA = "dwa"  # a dynamic-window baseline, no optimisation
    ORACLE = "oracle"  # cfc-sca given the true motion of every node and jammer by its caller
    #: cfc-sca-fast given the true motion: the companion's planner at its own speed with perfect information (a
    #: flight that fails with it fails for the planner or the machine, not for the predictions)
    ORACLE_FAST = "oracle-fast"
    CFC_SCA_PAPER = "cfc-sca-paper"  # the paper's protocol: K fixed from the CFC initial path
    ASTAR_SCA_PAPER = "astar-sca-paper"  # the paper's A* baseline: K fixed from the A* initial path

    @classmethod
    def parse(cls, name: str) -> PlannerKind:
        """The planner called ``name``; :class:`PlannerError` naming the choices when there is none."""
        try:
            return cls(name)
        except ValueError:
            raise PlannerError(f"unknown planner {name!r} (expected one of {', '.join(PLANNERS)})") from None


PLANNERS = tuple(k.value for k in PlannerKind)


def make_planner(name: PlannerKind | str, mission: Mission) -> Planner:
    """A planner by name (see :class:`PlannerKind`)."""
    kind = PlannerKind.parse(name)
    label = kind.value
    if kind is PlannerKind.CFC_SCA:
        return CfcScaPlanner(mission, label, FAST_GRID, PAPER_GRID, long=LONG_GRID)
    if kind is PlannerKind.CFC_SCA_FAST:
        return CfcScaPlanner(mission, label, FAST_GRID, long=LONG_GRID)
    if kind is PlannerKind.ORACLE:
        return CfcScaPlanner(mission, label, FAST_GRID, PAPER_GRID, wants_truth=True, long=LONG_GRID)
    if kind is PlannerKind.ORACLE_FAST:
        return CfcScaPlanner(mission, label, FAST_GRID, wants_truth=True, long=LONG_GRID)
    if kind is PlannerKind.ASTAR_SCA:
        from companion.planning.astar import astar_initial_path

        return CfcScaPlanner(mission, label, FAST_GRID, initial=astar_initial_path, long=LONG_GRID)
    if kind is PlannerKind.CFC_SCA_PAPER:
        return CfcScaPlanner(mission, label, FAST_GRID, fixed_horizon=True)
    if kind is PlannerKind.ASTAR_SCA_PAPER:
        from companion.planning.astar import astar_initial_path

        return CfcScaPlanner(mission, label, FAST_GRID, initial=astar_initial_path, fixed_horizon=True)
    from companion.planning.dwa.planner import DwaPlanner

    return DwaPlanner(mission, label)


__all__ = [
    "PLANNERS",
    "Planner",
    "PlannerError",
    "PlannerKind",
    "cold_replan",
    "make_planner",
]
