"""The CFC-guided SCA planners: :class:`CfcScaPlanner`.

``cfc-sca`` is the paper's method on the paper's grid (one control interval per
slot). ``cfc-sca-fast`` is the same method on a coarse grid (0.5 s intervals of
piecewise-constant jerk), checked at interval ends and midpoints with small
margins, and its result is sampled exactly onto the slot grid.

Both go beyond the paper's fixed K (taken from the initial path): they bisect
for the smallest number of intervals for which the SCA finds a plan that passes
the independent check (:mod:`companion.planning.safety`) and collects every node's data
under the true expected-rate model, keeping the paper's K as the upper end.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from companion.model.kinematics import KinematicState, rollout
from companion.model.mission import Mission
from companion.planning.corridor import InitialPath, direct_initial_path, initial_path
from companion.planning.feasibility import evidence
from companion.planning.kinematic import kinematic_limit
from companion.planning.obstacles import correct
from companion.planning.plan import Plan, SolveStatus, fallback, remaining_lower_bound_s
from companion.planning.sca import horizons, iteration
from companion.planning.sca.convex import (
    IPOPT_IMPROVE,
    ConvexSubproblem,
    ScaConfig,
    intervals_for,
    is_built,
    ladder_size,
    ladder_sizes,
    subproblem,
)
from companion.planning.sca.iteration import Attempt
from companion.planning.scene import PlanRequest

log = logging.getLogger(__name__)


#: A warm replan that verifies neither at the previous arrival nor one interval later tries this much later
#: (× the remaining intervals) before the flight loop falls back on a cold replan.
WARM_STRETCH = 0.1
#: Every this many warm replans, one first tries to arrive one interval earlier; after each such try that does not
#: verify, the gap to the next doubles, up to :data:`SHORTEN_EVERY_MAX` (a try that fails costs up to eight times a
#: replan that keeps the arrival: on the reference mission all nine failed, and they and the IPOPT take-overs after
#: them made the p95 of its warm replans); one that verifies brings the gap back to ``SHORTEN_EVERY``.
SHORTEN_EVERY = 5
SHORTEN_EVERY_MAX = 40
#: A replan in flight (warm, or cold) that is short of data is flown (``SolveStatus.IMPROVED``) when it misses at
#: least this fraction less data than the plan it replaces, flown on. Before, it failed, and the old plan flew on,
#: further short; random-1-0076 collected nothing from a static node while 140 of its 140 replans were dropped.
IMPROVEMENT = 0.02
#: The horizons a cold plan probes above the fastest path when that path is short of data, × its duration.
GALLOP = (1.1, 1.25, 1.5, 2.0)
#: A bisection probe may solve a larger subproblem its search has solved already, up to this × its intervals.
REUSE_RATIO = 1.8
#: A cold plan whose shorter seed (the direct path, or the initial path) is longer than this (s), capped by the time
#: the flight has left, is searched on the planner's long grid (:data:`companion.planning.sca.grids.LONG_GRID`), and
#: its warm replans stay on it.
#: Half the intervals: five-node random missions' subproblems had 163–297 one-second intervals, where fatrop gives up
#: more often and IPOPT takes over for 10–30 s a solve; their flights' replans came back too late to be flown. The
#: reference mission (direct seed 61 s), multi-node (127 s) and the one-node hard missions stay on the 1 s grid.
LONG_GRID_AFTER_S = 150.0
#: A cold replan in flight stops bisecting once its bracket is within this share of the horizon it holds (a first
#: plan bisects to the interval), and its plan is not polished: the warm replans that follow carry its SCA on. Its
#: solving is flight time spent on an old plan: five-node random missions' cold replans took 20–60 s, and 9 of their
#: flights timed out.
COLD_REPLAN_TOLERANCE = 0.05


class CfcScaPlanner:
    """CFC initial path → obstacle correction → SCA, with a minimum-time search.

    ``coarse`` is the grid the search runs on; ``long`` (optional) a coarser one for plans expected to be longer
    than :data:`LONG_GRID_AFTER_S`, kept by their warm replans; ``fine`` (optional) re-solves the
    best coarse plan on a finer grid and searches the last coarse interval slot
    by slot (coarse-to-fine), which is how ``cfc-sca`` reaches the paper's grid
    without a slot-grid bisection.
    """

    def __init__(
        self,
        mission: Mission,
        name: str,
        coarse: ScaConfig,
        fine: ScaConfig | None = None,
        warm_iterations: int = 1,
        initial: Callable[[PlanRequest], InitialPath] | None = None,
        wants_truth: bool = False,
        fixed_horizon: bool = False,
        long: ScaConfig | None = None,
    ) -> None:
        self.name = name
        self.mission = mission
        self.coarse = coarse
        self.long = long  # the grid of long plans (see LONG_GRID_AFTER_S); None: always ``coarse``
        self.fine = fine
        self.warm_iterations = warm_iterations
        self.initial = initial or cfc_initial_path
        self.wants_truth = wants_truth  # the oracle: the caller gives it the true motion
        self.fixed_horizon = fixed_horizon  # the paper's protocol: K from the initial path, no time search
        self._warm_count = 0
        self._next_earlier = SHORTEN_EVERY  # the warm replan (its count) that next tries to arrive earlier
        self._earlier_gap = SHORTEN_EVERY
        self._sigmas = mission.planner.uncertainty_sigmas  # the margin of the plan being made (see _plan)
        self._solved_sizes: set[tuple[ScaConfig, int]] = set()  # what the search being made solved (see _bisect)
        self._tolerance = 0.0  # the bisection's bracket, × its horizon, of the search being made (see _plan_at)
        # sizes to build when the planner is idle, and the solver of each (None: the subproblem; see build_deferred)
        self._deferred: list[tuple[ScaConfig, int, str | None]] = []

    # ---------------------------------------------------------------- helpers
    def problem(self, config: ScaConfig, intervals: int) -> ConvexSubproblem:
        """A built subproblem with at least ``intervals`` intervals (see :func:`sca.subproblem`)."""
        return subproblem(self.mission, intervals, config)

    def cold_grid(self, req: PlanRequest, path: InitialPath | None = None) -> ScaConfig:
        """The grid a cold plan from ``req`` is searched on: ``long`` when the shorter seed (the initial path
        ``path``, computed when not given, and for Algorithm 1's planners the direct path), capped by the time the
        flight has left, is longer than :data:`LONG_GRID_AFTER_S`; else ``coarse``."""
        if self.long is None or self.fixed_horizon:
            return self.coarse
        dt = self.mission.planner.slot_s
        expected_s = min((path or self.initial(req)).slots * dt, req.max_duration_s)
        if expected_s > LONG_GRID_AFTER_S and self.initial is cfc_initial_path:
            expected_s = min(expected_s, correct(direct_initial_path(req), req).slots * dt)
        return self.long if expected_s > LONG_GRID_AFTER_S else self.coarse

    def grid_of(self, plan: Plan) -> ScaConfig:
        """The grid ``plan`` was made on (its warm replans stay on it): ``long`` or ``coarse``."""
        if self.long is not None and plan.grid_slots == self.long.interval_slots:
            return self.long
        return self.coarse

    def prepare(self, req: PlanRequest) -> float:
        """Build the subproblems a cold plan from ``req`` needs; returns the seconds spent.

        From a start at rest the kinematic limit, the search's seed, and every ladder
        size from the search's lower end (the remaining lower bound) up to the seed's
        two probes (one interval beyond the limit's duration), which those probes and
        the search below them use; otherwise every size from the lower end to the
        upper end of the search (the initial path's K, the paper's, or the direct
        seed's when shorter). Building is pure computation but takes seconds, so the
        companion does it before flight. The rest is deferred to the planner's idle
        time (:meth:`build_deferred`), in the order the first plan's search asks for
        it: the gallop's horizons above the seed (:func:`gallop_horizons`), the upper
        end, where a search that finds nothing near the fastest path starts, then, for
        the sizes of the search up to :data:`horizons.FALLBACK_MAX_INTERVALS`, the IPOPT
        that the tries that can only improve a plan hand over to (0.15 s of the
        reference mission's first plan when it was built there), and last the sizes
        below the lower end, which only replans near the end of a flight use. Until
        2026-12-25 they were built largest first, so a five-node mission's first plan,
        asked while the vehicle climbed, waited for the upper end (163 intervals) and
        then built the gallop's 67 and 90 itself. The solvers not built by the first
        plan are dropped then (see :meth:`defer_replans`).
        """
        t0 = time.perf_counter()
        path = self.initial(req)
        cfg = self.cold_grid(req, path)
        top = n_hi = self._upper_end(req, path, cfg)
        direct = None if self.fixed_horizon else self._direct_seed(req, cfg)
        # where a search that finds nothing near the fastest path starts: the shorter seed (see _seeded_search)
        upper = ladder_size(min(n_hi, direct[0]) if direct is not None else n_hi)
        later = []
        if _at_rest(req) and not self.fixed_horizon:  # the seed of the search from a start at rest (seconds of IPOPT)
            limit = kinematic_limit(self.mission, req.start.position_m)
            # the seed's two probes and the search below them (see _kinematic_seed); the gallop's horizons above
            # them (see _gallop) are deferred
            seed = intervals_for(limit.time_s, self.mission, cfg) + 1
            top = min(top, seed)
            later = [ladder_size(n) for n in gallop_horizons(seed, n_hi)]
        later.append(upper)
        # every ladder size from the lowest a probe can ask for up to there: building one costs more than a solve
        # (built here, before flight, they are off the first plan's critical path)
        lowest = ladder_size(max(1, horizons.lowest(req, cfg)))
        sizes = ladder_sizes(top)
        for size in sizes:
            if size >= lowest:
                self.problem(cfg, size)
        # ahead of anything deferred before, in the order the first plan's search asks for them (a first plan
        # asked before they are all built waits for the one in progress and builds the rest it reaches itself):
        # the gallop's horizons, the upper end, the improving IPOPT, then the sizes only replans use
        queue: list[tuple[ScaConfig, int, str | None]] = [(cfg, size, None) for size in later]
        if not self.fixed_horizon:
            # the sizes built before flight, the gallop's first and the upper end
            searched = {size for size in sizes if size >= lowest} | set(later[:1]) | {upper}
            improving = sorted(s for s in searched if s <= horizons.FALLBACK_MAX_INTERVALS)
            queue += [(cfg, size, IPOPT_IMPROVE) for size in improving]
        queue += [(cfg, size, None) for size in reversed(sizes) if size < lowest]
        queued = dict.fromkeys(queue)
        self._deferred = [*queued, *(item for item in self._deferred if item not in queued)]
        return time.perf_counter() - t0

    def prepare_replans(self, plan: Plan) -> float:
        """Build every ladder size the replans along ``plan`` can ask for (what :meth:`defer_replans` defers, and
        what :meth:`prepare` deferred) now; returns the seconds."""
        t0 = time.perf_counter()
        self.defer_replans(plan)
        while self.build_deferred():
            pass
        return time.perf_counter() - t0

    def defer_replans(self, plan: Plan) -> None:
        """Defer the build of every ladder size the replans along ``plan`` can ask for (see
        :meth:`build_deferred`): the replans shrink through them from the plan's size down, one every few
        seconds of flight, so the companion builds them while its planner would otherwise wait. The solvers
        deferred for the first plan (see :meth:`prepare`) and not built by then are dropped: on a five-node
        mission one is 1.6–2.7 s of IPOPT's creation, which a warm replan that came meanwhile would wait for,
        and a later cold replan that needs one creates it. So are the sizes deferred for the first plan's search
        above ``plan``'s (the gallop's and the upper end it did not reach), which a warm replan would otherwise
        wait for."""
        cfg = self.grid_of(plan)
        sizes = ladder_sizes(intervals_for(plan.trajectory.duration_s, self.mission, cfg))
        self._deferred = [item for item in self._deferred if item[2] is None and item[1] <= sizes[-1]]
        self._defer(cfg, sizes)

    def _defer(self, cfg: ScaConfig, sizes: list[int], solver: str | None = None) -> None:
        """Defer the build of ``sizes``, or with ``solver`` of that solver for each (the subproblem first)."""
        known = set(self._deferred)
        self._deferred.extend((cfg, size, solver) for size in sizes if (cfg, size, solver) not in known)
        # the subproblems before any solver they can hand over to, the largest first: the replans reach the smaller
        # sizes later
        self._deferred.sort(key=lambda item: (item[2] is not None, -item[1]))

    def build_deferred(self) -> bool:
        """Make the first deferred build not done yet; False when none is left. One build is a fraction of a
        second on the reference mission (seconds on a five-node one); the executor calls this between requests,
        and a request that comes meanwhile waits for the one build."""
        while self._deferred:
            cfg, size, solver = self._deferred.pop(0)
            if solver is None and not is_built(self.mission, size, cfg):
                self.problem(cfg, size)
                return True
            if solver is not None and is_built(self.mission, size, cfg):  # a solver of a subproblem kept
                prob = self.problem(cfg, size)
                # only the improving IPOPT is deferred (see prepare); none where this process has no IPOPT
                if solver in prob.fallback(improve_only=True) and not prob.has_solver(solver):
                    prob.build_solver(solver)
                    return True
        return False

    def _probe(
        self,
        req: PlanRequest,
        cfg: ScaConfig,
        active: int,
        path_m: np.ndarray,
        size: int,
        iterations: int,
        stop_when_feasible: bool,
        robust: bool = True,
        improve_only: bool = False,
    ) -> Attempt:
        prob = self.problem(cfg, size)
        self._solved_sizes.add((cfg, prob.n))
        ref, states = iteration.reference(self.mission, prob, active, path_m)
        guess = prob.guess(states, np.zeros((prob.n, 3)))
        return iteration.run(
            self.name, req, prob, active, ref, guess, iterations, stop_when_feasible, self._sigmas, robust, improve_only
        )

    def _search(
        self,
        req: PlanRequest,
        cfg: ScaConfig,
        path_m: np.ndarray,
        n_hi: int,
        n_lo: int,
        stats: dict,
        widen: bool = True,
    ) -> tuple[Attempt | None, int, Attempt]:
        """Smallest feasible number of intervals in (n_lo, n_hi], by bisection; ``widen``: past n_hi too, up to
        the time the flight has left (``req.max_duration_s``)."""
        best: Attempt | None = None
        best_n = n_hi
        last: Attempt | None = None
        n_max = horizons.longest(req, cfg)
        # the upper end first, widened if the SCA cannot meet it
        tries = [min(math.ceil(n_hi * grow), n_max) for grow in ((1.0, 1.3, 1.7) if widen else (1.0,))]
        for n in dict.fromkeys(tries):
            att = _counted(stats, cfg, n, self._probe(req, cfg, n, path_m, n, cfg.max_iterations, True))
            last = att
            if att.feasible:
                best, best_n = att, n
                break
        if best is None:
            assert last is not None
            return None, n_hi, last
        return self._bisect(req, cfg, best, best_n, n_lo, stats)

    def _bisect(
        self, req: PlanRequest, cfg: ScaConfig, best: Attempt, hi: int, lo: int, stats: dict
    ) -> tuple[Attempt, int, Attempt]:
        """Smallest feasible number of intervals in (lo, hi], each probe re-timing the best plan so far.

        Each probe solves the ladder size of its own horizon, or a larger size this search has solved already
        when that carries at most :data:`REUSE_RATIO` × the intervals the probe uses: building a size costs
        about what a probe's solves on it do (random-1-0016's first plan built 220 intervals, 16 s, for one probe
        of 168 that fell short in one solve of 3 s; on its 297 it would have taken about 4 s). Only this
        search's sizes count, not what happens to be built, so a plan does not depend on what came before it.
        A cold replan in flight stops within :data:`COLD_REPLAN_TOLERANCE` of the horizon it holds."""
        while hi - lo > max(1, math.floor(self._tolerance * hi)):
            mid = (lo + hi) // 2
            reuse = [size for c, size in self._solved_sizes if c == cfg and mid <= size <= REUSE_RATIO * mid]
            size = min(reuse) if reuse else mid
            att = _counted(
                stats,
                cfg,
                mid,
                self._probe(req, cfg, mid, best.trajectory.position_m, size, cfg.max_iterations, True, False),
            )
            log.debug("probe %d: %s after %d iterations %s", mid, att.feasible, att.iterations, att.reason)
            if att.feasible:
                hi, best = mid, att
            else:
                lo = mid
        return best, hi, best

    def _upper_end(self, req: PlanRequest, path: InitialPath, cfg: ScaConfig) -> int:
        """The search's upper end, in intervals: the initial path's K (the paper's), or the time the flight has
        left when that is shorter (a longer plan would time out; the paper's protocol keeps its K)."""
        n = intervals_for(path.slots * self.mission.planner.slot_s, self.mission, cfg)
        return n if self.fixed_horizon else min(n, horizons.longest(req, cfg))

    def _direct_seed(self, req: PlanRequest, cfg: ScaConfig) -> tuple[int, np.ndarray] | None:
        """The "low and early" seed of Algorithm 1's planners: its intervals and positions (K+1, 3) ENU m."""
        if self.initial is not cfc_initial_path:
            return None
        direct = correct(direct_initial_path(req), req)
        n = intervals_for(direct.slots * self.mission.planner.slot_s, self.mission, cfg)
        return min(n, horizons.longest(req, cfg)), direct.position_m

    def _seeded_search(
        self,
        req: PlanRequest,
        cfg: ScaConfig,
        path_m: np.ndarray,
        n_path: int,
        n_lo: int,
        refine: bool,
        stats: dict,
        galloped: tuple[Attempt | None, int, Attempt | None],
    ) -> tuple[Attempt | None, int, Attempt]:
        """The search from the initial paths after the gallop (``galloped``: its best, horizon and last attempt).

        Seeds: the planner's initial path (``path_m``, ``n_path`` intervals; the horizons the gallop found short
        on it are not probed again) and, for Algorithm 1's, the "low and early" direct path (straight to each
        node at the floor, dwelling at the rate there), which serves low, closing corridors and heavy data where
        Algorithm 1's collection timed at the threshold rate is slow. When the gallop found a plan, the direct
        path is probed below it. When it found none, the shorter seed is searched first (its probes are the
        smaller subproblems, and its plan bounds the other's search), then the other probed below the best
        horizon so far, or searched whole when the first found nothing. Whenever a seed shortens the best
        horizon (its probe verified, then bisected down), the other gets another try below it, until neither
        does: the two land in different local optima (hard-five-nodes: 162 intervals from one, 153 from the
        other below it). On a five-node random mission Algorithm 1's path was 651 intervals and the direct one
        224: searching the longer first spent half of a 321 s cold plan on subproblems larger than the plan it
        found (146 intervals).
        """
        best, best_n, last = galloped
        seeds = [(n_path, path_m, max(n_lo, stats.get("gallop_short_at", n_lo)))]
        direct = self._direct_seed(req, cfg)
        if direct is not None:
            seeds.append((*direct, n_lo))
        # the shorter first; where both are cut to the time left, the shorter path (random-1-0016's first plan
        # spent 38 s of IPOPT on Algorithm 1's 300+ s path squeezed into 297 intervals before the direct path);
        # stable: the initial path first on a tie
        order = sorted(range(len(seeds)), key=lambda i: (seeds[i][0], len(seeds[i][1])))
        # the seeds still to try below the best horizon: all but the one that found it (the gallop: the path's)
        pending = deque(i for i in order if best is None or i != 0)
        while pending:
            i = pending.popleft()
            n_seed, seed_m, floor_n = seeds[i]
            if best is None:
                best, best_n, last = self._search(req, cfg, seed_m, n_seed, floor_n, stats, widen=refine)
                found = best is not None
            elif min(n_seed, best_n - 1) > floor_n + 1:
                n_try = min(n_seed, best_n - 1)
                # a plan is in hand: IPOPT takes over only where it is cheap (see horizons.FALLBACK_MAX_INTERVALS)
                att = _counted(
                    stats,
                    cfg,
                    n_try,
                    self._probe(
                        req, cfg, n_try, seed_m, n_try, cfg.max_iterations, True, horizons.cheap_fallback(n_try), True
                    ),
                )
                found = att.feasible
                if found:
                    best, best_n, last = self._bisect(req, cfg, att, n_try, floor_n, stats)
            else:
                found = False
            if found:  # a shorter horizon from this seed: the others get another try below it
                pending = deque(j for j in order if j != i)
        assert last is not None
        return best, best_n, last

    def _kinematic_seed(self, req: PlanRequest, cfg: ScaConfig, n_hi: int, stats: dict) -> tuple[int, Attempt] | None:
        """Probe the obstacle-aware fastest path (from a start at rest) at its own duration.

        Returns the number of intervals and the attempt when it verifies (every
        node's data collected on the way), else None. A start that is moving, or a
        fastest path no shorter than the initial path, is not probed.
        """
        if not _at_rest(req):
            return None
        limit = kinematic_limit(self.mission, req.start.position_m)
        stats["kinematic_limit_s"] = limit.time_s
        dt = self.mission.planner.slot_s
        n_kin = intervals_for(limit.time_s, self.mission, cfg)
        if n_kin >= n_hi:
            return None
        path = limit.position_at(np.arange(round(limit.time_s / dt) + 1) * dt)
        for n in (n_kin, n_kin + 1):  # fatrop alone: the tightest horizons, most often short (IPOPT's build costs)
            att = _counted(stats, cfg, n, self._probe(req, cfg, n, path, n, cfg.max_iterations, True, False))
            if att.feasible:
                return n, att
        stats["seed_short_at"] = n_kin + 1  # the fastest path, short of data: the search gallops up from here
        return None

    def _gallop(
        self, req: PlanRequest, cfg: ScaConfig, path_m: np.ndarray, lo: int, n_hi: int, n_lo: int, stats: dict
    ) -> tuple[Attempt | None, int, Attempt | None]:
        """Smallest feasible number of intervals above ``lo`` (where the fastest path fell short of data): a few
        horizons growing from it (:data:`GALLOP`), then bisection below the first feasible one. A minimum-time
        plan sits near the kinematic limit, so this probes fewer and smaller subproblems than bisecting down from
        the initial path's horizon; (None, n_hi, last) when none of them is feasible."""
        last: Attempt | None = None
        for n in gallop_horizons(lo, n_hi):
            # fatrop alone, as the bisection's probes: IPOPT taking over a short horizon runs to its limit
            att = _counted(stats, cfg, n, self._probe(req, cfg, n, path_m, n, cfg.max_iterations, True, False))
            last = att
            if att.feasible:
                return self._bisect(req, cfg, att, n, max(lo, n_lo), stats)
            lo = n
            stats["gallop_short_at"] = n  # the search below n_hi need not probe under it again
        return None, n_hi, last

    def _result(
        self,
        req: PlanRequest,
        att: Attempt,
        status: SolveStatus,
        t_start: float,
        stats: dict,
        path_m: np.ndarray,
        paper_slots: int,
        detail: str,
    ) -> Plan:
        return Plan(
            planner=self.name,
            status=status,
            trajectory=att.trajectory,
            t0_s=req.t0_s,
            expected_bits=att.bits if att.bits.size else np.zeros(len(self.mission.nodes)),
            required_bits=np.maximum(req.remaining_bits, 0.0),
            initial_path_m=path_m,
            iterations=stats["iterations"],
            solve_time_s=time.perf_counter() - t_start,
            lower_bound_s=remaining_lower_bound_s(req),
            paper_slots=paper_slots,
            detail=detail,
            margin_dropped=self._sigmas < self.mission.planner.uncertainty_sigmas and iteration.uncertain(req),
            probes=tuple(stats["probes"]),
            kinematic_limit_s=stats.get("kinematic_limit_s"),
            grid_slots=stats.get("grid_slots"),
        )

    # ------------------------------------------------------------------- API
    def plan(self, req: PlanRequest) -> Plan:
        """A cold plan that collects every node's data, or failed; with ``req.accept_short`` (a flight's first plan)
        the attempt least short of data when it beats holding at the start (``improved``, see :meth:`_improved`)."""
        return self._plan(req, refine=True, explain=True)

    def plan_cold(self, req: PlanRequest, previous: Plan | None = None) -> Plan:
        """A cold replan in flight: the coarse search only (the fine grid takes seconds), not widened past the
        initial path's horizon, and no feasibility evidence when it fails: the loop keeps flying the current plan
        and acts on the evidence of a first plan only (a five-node flight spent most of its time computing
        evidence for failed cold replans, then on the widened probes of their searches, the largest subproblems).
        When none of its probes collects every node's data, the one least short is ``improved`` if it beats
        ``previous`` (the plan the loop flies on) as a warm replan must (see :meth:`replan`)."""
        return self._plan(req, refine=False, explain=False, previous=previous)

    def _plan(self, req: PlanRequest, refine: bool, explain: bool, previous: Plan | None = None) -> Plan:
        """A cold plan with the mission's uncertainty margin; where none exists with it, one without.

        The margin asks the node to clear the threshold k σ farther away; when that cannot be flown
        (a corridor narrower than the uncertainty), flying the nominal plan and replanning on fresh
        reports beats not flying at all. The plan records it (``Plan.margin_dropped``), and warm
        replans keep it; the next cold plan tries the margin again.
        """
        k = self.mission.planner.uncertainty_sigmas
        if k <= 0.0 or not iteration.uncertain(req):
            self._sigmas = k
            return self._plan_at(req, refine, explain=explain, previous=previous)
        t_start = time.perf_counter()
        self._sigmas = k
        robust = self._plan_at(req, refine, explain=False, previous=previous)
        if robust.usable and robust.status is not SolveStatus.IMPROVED:
            return robust
        log.info("%s: no plan with the %.3g σ uncertainty margin (%s); planning without", self.name, k, robust.detail)
        self._sigmas = 0.0
        try:
            nominal = self._plan_at(req, refine, explain=explain, previous=previous)
        finally:
            self._sigmas = k
        if robust.status is SolveStatus.IMPROVED and nominal.status in (SolveStatus.IMPROVED, SolveStatus.FAILED):
            return robust  # short of data either way: the one that keeps the margin
        why = "without the uncertainty margin (none with it)"
        return replace(
            nominal,
            detail=f"{nominal.detail}; {why}" if nominal.detail else why,
            iterations=robust.iterations + nominal.iterations,
            solve_time_s=time.perf_counter() - t_start,
        )

    def _plan_at(self, req: PlanRequest, refine: bool, explain: bool, previous: Plan | None = None) -> Plan:
        """The cold plan at the current margin; ``explain``: a failure carries the feasibility evidence;
        ``previous``: the plan flown on if this one fails, or with ``req.accept_short`` (and no ``previous``) a hold
        at the start (see :meth:`_improved`)."""
        t_start = time.perf_counter()
        self._solved_sizes = set()
        self._tolerance = 0.0 if refine else COLD_REPLAN_TOLERANCE
        path = self.initial(req)
        cfg = self.cold_grid(req, path)
        paper_slots = path.slots
        stats: dict = {"iterations": 0, "probes": [], "grid_slots": cfg.interval_slots}
        n_hi = self._upper_end(req, path, cfg)
        n_lo = horizons.lowest(req, cfg)
        seeded = None if self.fixed_horizon else self._kinematic_seed(req, cfg, n_hi, stats)
        if self.fixed_horizon:  # §3–4 of the paper: the SCA at the initial path's K
            att = _counted(
                stats, cfg, n_hi, self._probe(req, cfg, n_hi, path.position_m, n_hi, cfg.max_iterations, False)
            )
            best, best_n, last = (att if att.feasible else None), n_hi, att
        elif seeded is not None:  # the fastest path already collects the data: search below it only
            n_kin, att = seeded
            best, best_n, last = self._bisect(req, cfg, att, n_kin, n_lo, stats)
        else:
            # up from where the fastest path fell short of data, or from the lower bound (a moving start)
            base = stats.get("seed_short_at", n_lo + 1)
            galloped = self._gallop(req, cfg, path.position_m, base, n_hi, n_lo, stats)
            best, best_n, last = self._seeded_search(req, cfg, path.position_m, n_hi, n_lo, refine, stats, galloped)
        if best is None:
            improved = self._improved(req, previous, stats, t_start, path.position_m, paper_slots, "cold")
            if improved is not None:
                return improved
            # evidence, when the mission cannot be done (a first plan short of data sets off before it: the evidence
            # costs seconds a node, 7 s for one on a 600 s horizon, and the flight collects what it can meanwhile)
            why = evidence(req) if explain else []
            detail = "infeasible: " + "; ".join(why) if why else last.reason
            log.warning("%s: no feasible plan (%s)", self.name, detail)
            return self._result(req, last, SolveStatus.FAILED, t_start, stats, path.position_m, paper_slots, detail)
        if not self.fixed_horizon and refine:
            # the plan is verified already: IPOPT takes over only where it is cheap (see
            # horizons.FALLBACK_MAX_INTERVALS); a cold replan in flight is not polished (see COLD_REPLAN_TOLERANCE)
            polish = self._probe(
                req,
                cfg,
                best_n,
                best.trajectory.position_m,
                best_n,
                cfg.max_iterations,
                False,
                horizons.cheap_fallback(best_n),
                improve_only=True,
            )
            stats["iterations"] += polish.iterations
            if polish.feasible:
                best = polish
        if self.fine is not None and refine:
            best = self._refine(req, best, best_n * cfg.interval_slots, cfg.interval_slots, stats)
        status = SolveStatus.OPTIMAL if best.converged else SolveStatus.FEASIBLE
        return self._result(req, best, status, t_start, stats, path.position_m, paper_slots, "")

    def _refine(self, req: PlanRequest, coarse: Attempt, slots: int, step: int, stats: dict) -> Attempt:
        """Re-solve on the fine grid and search the last coarse interval slot by slot."""
        fine = self.fine
        assert fine is not None
        m = fine.interval_slots
        n_hi = slots // m
        # every probe stops at its first verified iterate (a verdict is all the search needs from it); the
        # horizon found is then polished to convergence, as on the coarse grid
        att = _counted(
            stats,
            fine,
            n_hi,
            self._probe(req, fine, n_hi, coarse.trajectory.position_m, n_hi, fine.max_iterations, True),
        )
        if not att.feasible:
            log.info(
                "%s: the fine grid did not verify the coarse plan (%s); keeping the coarse one", self.name, att.reason
            )
            return coarse
        # the coarse grid's margins make it conservative: search two coarse intervals down (not below the limit)
        floor_s = remaining_lower_bound_s(req)
        if _at_rest(req):
            floor_s = kinematic_limit(self.mission, req.start.position_m).time_s
        lo = max(0, n_hi - 2 * step // m - 1, math.floor(floor_s / (m * self.mission.planner.slot_s)) - 1)
        best, hi = att, n_hi
        while hi - lo > 1:
            mid = (lo + hi) // 2
            a = _counted(
                stats,
                fine,
                mid,
                self._probe(req, fine, mid, best.trajectory.position_m, n_hi, fine.max_iterations, True),
            )
            if a.feasible:
                hi, best = mid, a
            else:
                lo = mid
        polish = self._probe(req, fine, hi, best.trajectory.position_m, n_hi, fine.max_iterations, False)
        stats["iterations"] += polish.iterations
        return polish if polish.feasible else best

    def replan(self, req: PlanRequest, previous: Plan) -> Plan:
        """Warm replan: the previous plan, shifted to ``req.t0_s``, as reference and guess.

        Keeps the previous arrival time (real-time iteration: ``warm_iterations``
        SCA steps per replan, the SCA carrying on across replans). If that is not
        verified feasible, the attempt within the limits that is least short of data
        is ``improved`` when it misses :data:`IMPROVEMENT` less data than the previous
        plan flown on would, under the same predictions (the SCA then carries on from
        it at the next replan); otherwise the plan is ``failed`` and the caller decides
        whether to plan cold (the flight loop does, with a cold request's lead time).
        """
        t_start = time.perf_counter()
        self._sigmas = 0.0 if previous.margin_dropped else self.mission.planner.uncertainty_sigmas  # see _plan
        cfg = self.grid_of(previous)
        elapsed = req.t0_s - previous.t0_s
        # the arrival kept across replans, not the previous plan's own: a horizon of whole intervals ends up to an
        # interval after it, and measured from there each replan would push the arrival back (by about a second a
        # replan on 2 s intervals replanned every second; hard-five-nodes ended 315 m short of the end at the limit)
        arrival_s = previous.target_arrival_s
        # no horizon past the time the flight has left: the limit ends the mission there, and a plan stretched past
        # it spreads its collection over time the flight does not have (random-1-0076's warm replans, short of
        # data, stretched 10 % a replan from 236 to 426 s against 274 s left, and it timed out 13 % short of n5)
        cap = horizons.within_time_left(req, cfg)
        wanted = max(1, intervals_for(max(arrival_s - req.t0_s, 0.0), self.mission, cfg))
        keep = min(wanted, cap)
        self._warm_count += 1
        # keep the arrival; now and then (see SHORTEN_EVERY) a replan first tries one interval less (the arrival
        # may move earlier); one more interval with two SCA steps if keeping it does not verify, then WARM_STRETCH
        # later with three (hard-five-nodes: 17 warm replans fell back on a cold one, each tens of seconds of
        # solving, 3 with the stretch)
        longer = keep + max(2, math.ceil(WARM_STRETCH * keep))
        earlier = [(keep - 1, 1)] if keep > 1 and self._warm_count >= self._next_earlier else []
        stats: dict = {"iterations": 0, "probes": [], "grid_slots": cfg.interval_slots}
        att: Attempt | None = None
        path, k = previous.initial_path_m, previous.paper_slots
        # (intervals, × warm_iterations)
        for active, steps in horizons.capped([*earlier, (keep, 1), (keep + 1, 2), (longer, 3)], cap):
            att = _counted(
                stats,
                cfg,
                active,
                self._warm(req, previous, elapsed, cfg, active, steps * self.warm_iterations, robust=active >= keep),
            )
            if earlier and active == keep - 1:
                self._earlier_gap = SHORTEN_EVERY if att.feasible else min(2 * self._earlier_gap, SHORTEN_EVERY_MAX)
                self._next_earlier = self._warm_count + self._earlier_gap
            if att.feasible:
                plan = self._result(req, att, SolveStatus.FEASIBLE, t_start, stats, path, k, "warm")
                return replace(plan, kept_arrival_s=arrival_s) if active == keep == wanted else plan
        assert att is not None
        improved = self._improved(req, previous, stats, t_start, path, k, "warm")
        if improved is not None:
            return improved
        log.info("%s: warm replan not verified (%s)", self.name, att.reason)
        detail = f"warm replan not verified: {att.reason}"
        return self._result(req, att, SolveStatus.FAILED, t_start, stats, path, k, detail)

    def _improved(
        self, req: PlanRequest, previous: Plan | None, stats: dict, t_start: float, path: np.ndarray, k: int, how: str
    ) -> Plan | None:
        """The search's attempt least short of data (``stats["closest"]``, within the limits) as an ``improved``
        plan, when it misses :data:`IMPROVEMENT` less data than ``previous`` flown on from ``req.t0_s`` (what the
        loop flies when a replan fails), both counted under ``req``'s predictions; else None.

        With ``req.accept_short`` and no ``previous`` (a flight's first plan, from rest) the loop holds the vehicle
        where the request starts until a plan comes: the attempt is measured against that hold over its own
        duration. The rest of the data is left to the replans, as after a short replan in flight (random-1-0077,
        -0103, -0141, -0190: four to eight five-node first plans failed in 186-233 s of solving while a node left
        the geofence for good; each node alone could have been collected before it left)."""
        closest: Attempt | None = stats.get("closest")
        if closest is None or (previous is None and not req.accept_short):
            return None
        if previous is None:
            tr = closest.trajectory
            held = rollout(KinematicState.at_rest(req.start.position_m), np.zeros((tr.slots, 3)), tr.slot_s)
            before = iteration.shortfall(req, iteration.counted_bits(req, held, self._sigmas))
            if before <= 0.0:
                return None
            how, than = f"{how}, set off short of data, the rest left to the replans", "holding at the start"
        else:
            before = iteration.shortfall(
                req, iteration.counted_bits(req, fallback(previous, req, 0.0, "").trajectory, self._sigmas)
            )
            than = "the previous plan"
        if closest.shortfall_bits > (1.0 - IMPROVEMENT) * before:
            return None
        detail = (
            f"{how}, {closest.reason}: {closest.shortfall_bits / 1e3:.1f} kbit short, {than} {before / 1e3:.1f} kbit"
        )
        log.info("%s: replan improved (%s)", self.name, detail)
        return self._result(req, closest, SolveStatus.IMPROVED, t_start, stats, path, k, detail)

    def _warm(
        self,
        req: PlanRequest,
        previous: Plan,
        elapsed: float,
        cfg: ScaConfig,
        active: int,
        iterations: int,
        robust: bool = True,
    ) -> Attempt:
        """``iterations`` SCA steps at ``active`` intervals of grid ``cfg`` from the previous plan shifted by
        ``elapsed``.

        ``robust=False`` (an attempt to arrive earlier) gives up when the structured solver does, instead of
        falling back to IPOPT: a horizon that is too short should fail fast."""
        prob = self.problem(cfg, active)
        horizon = active * prob.h_s
        # the previous plan as it is; when asked to arrive earlier, its rest compressed onto the horizon
        factor = max(1.0, (previous.trajectory.duration_s - elapsed) / horizon)
        t_prev = elapsed + prob.point_times_s() * factor
        ref = previous.trajectory.sample_many(t_prev).position_m
        ref[prob.point_times_s() > horizon + 1e-9] = np.asarray(self.mission.uav.end_m)
        st = previous.trajectory.sample_many(elapsed + np.arange(prob.n + 1) * prob.h_s * factor)
        states = np.hstack([st.position_m, st.velocity_m_s * factor, st.acceleration_m_s2 * factor**2])
        guess = prob.guess(states, np.zeros((prob.n, 3)))
        return iteration.run(self.name, req, prob, active, ref, guess, iterations, True, self._sigmas, robust)


def _counted(stats: dict, cfg: ScaConfig, active: int, att: Attempt) -> Attempt:
    """``att``, counted in the search's ``stats``: its iterations, its probe (horizon in slots, grid, verified) and,
    when it is within the limits but short of data, whether it is the least short so far (``stats["closest"]``)."""
    stats["iterations"] += att.iterations
    stats["probes"].append((active * cfg.interval_slots, cfg.interval_slots, att.feasible))
    closest = stats.get("closest")
    if att.reason.startswith("data short") and (closest is None or att.shortfall_bits < closest.shortfall_bits):
        stats["closest"] = att
    return att


def gallop_horizons(lo: int, n_hi: int) -> list[int]:
    """The horizons (intervals) the gallop probes above ``lo``, in order, below ``n_hi`` (see :data:`GALLOP`)."""
    out: list[int] = []
    for grow in GALLOP:
        n = max((out[-1] if out else lo) + 1, math.ceil(lo * grow))
        if n >= n_hi:
            break
        out.append(n)
    return out


def _at_rest(req: PlanRequest) -> bool:
    """The request starts at rest, where the kinematic limit (a rest-to-rest flight) applies."""
    return bool(np.linalg.norm(req.start.velocity_m_s) <= 1e-6 and np.linalg.norm(req.start.acceleration_m_s2) <= 1e-6)


def cfc_initial_path(req: PlanRequest) -> InitialPath:
    """Algorithm 1 then Algorithm 2: the corridor path, corrected for obstacles."""
    return correct(initial_path(req), req)
