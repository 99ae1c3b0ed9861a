"""Prediction uncertainty in the plan: known answers for the worst-case geometry, a
cross-check of the covariance against the filter's propagation, and a plan whose
data is checked against a brute-force worst case independent of the planner."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.model import radio
from companion.model.mission import Mission
from companion.model.motion import MotionModel, truth_models
from companion.planning import uncertainty
from companion.planning.plan import Plan
from companion.planning.planners import make_planner
from companion.planning.prediction import Track, TrackPrediction, propagate, update
from companion.planning.scene import PlanRequest

ROOT = Path(__file__).resolve().parents[1]


def test_displaced_moves_along_the_line_of_sight_and_stops_under_the_uav() -> None:
    uav = np.array([[10.0, 0.0, 50.0]])
    ent = np.array([[[0.0, 0.0, 0.0], [10.0, 30.0, 0.0]]])
    away = uncertainty.displaced(uav, ent, np.array([[5.0, 5.0]]), away=True)
    np.testing.assert_allclose(away[0], [[-5.0, 0.0, 0.0], [10.0, 35.0, 0.0]])
    toward = uncertainty.displaced(uav, ent, np.array([[15.0, 20.0]]), away=False)
    np.testing.assert_allclose(toward[0], [[10.0, 0.0, 0.0], [10.0, 10.0, 0.0]])  # the first stops under the UAV


def test_track_covariance_matches_the_filter_and_sigma_is_its_largest_horizontal_axis() -> None:
    tr = Track.start((1.0, 2.0, 0.0), 0.0)
    tr = update(tr, np.array([3.0, 1.0, 0.0]), 3.0, 1.0)
    tr = update(tr, np.array([5.0, 2.0, 0.0]), 3.0, 2.0)
    pred = TrackPrediction(tr)
    t = np.array([1.0, 2.0, 4.5, 30.0])
    expected = np.array([propagate(tr, ti).covariance[:3, :3] for ti in t])
    np.testing.assert_allclose(pred.covariance_m2(t), expected, rtol=1e-10, atol=1e-10)
    sigma = uncertainty.horizontal_sigma_m([pred], t)[:, 0]
    np.testing.assert_allclose(sigma, [np.sqrt(np.linalg.eigvalsh(c[:2, :2]).max()) for c in expected])
    assert np.all(np.diff(sigma[1:]) > 0)  # it grows over the horizon
    assert uncertainty.shifts_m([pred], np.array([1e4]), 2.0, 1e4)[0, 0] == uncertainty.MAX_SHIFT_M
    held = uncertainty.shifts_m([pred], np.array([2.0, 12.0, 40.0]), 1.0, 2.0)[:, 0]
    np.testing.assert_allclose(held, uncertainty.horizontal_sigma_m([pred], np.array([2.0, 12.0, 12.0]))[:, 0])


def _worst_bits(req: PlanRequest, plan: Plan, k: float) -> np.ndarray:
    """Bits per node with every node and jammer anywhere on its k σ circle (12 directions each), the worst combination
    slot by slot: brute force, not the planner's line-of-sight geometry. σ is the planner's contract: grown up
    to MARGIN_HORIZON_S ahead of the plan's start, held beyond, each shift capped at MAX_SHIFT_M."""
    tr = plan.trajectory
    t = req.t0_s + tr.t_s[1:]
    w = tr.position_m[1:]
    held = np.minimum(t, req.t0_s + uncertainty.MARGIN_HORIZON_S)
    ns = np.minimum(k * uncertainty.horizontal_sigma_m(req.nodes, held), uncertainty.MAX_SHIFT_M)
    js = np.minimum(k * uncertainty.horizontal_sigma_m(req.jammers, held), uncertainty.MAX_SHIFT_M)
    nodes, jams = req.node_positions_m(t), req.jammer_positions_m(t)
    ang = np.linspace(0.0, 2.0 * np.pi, 12, endpoint=False)
    dirs = np.stack([np.cos(ang), np.sin(ang), np.zeros_like(ang)], axis=1)
    out = []
    for i in range(nodes.shape[1]):
        worst = np.full(t.size, np.inf)
        for combo in itertools.product(range(len(dirs)), repeat=1 + jams.shape[1]):
            nd = nodes[:, i] + ns[:, i, None] * dirs[combo[0]]
            jd = jams + js[:, :, None] * dirs[list(combo[1:])][None]
            rate = radio.expected_rate_bps(req.channel, w, nd, req.node_power_w[i], jd, req.jammer_power_w)
            worst = np.minimum(worst, rate)
        out.append(float(radio.counted_bits(req.channel, worst).sum()))
    return np.array(out)


def _tracked(model: MotionModel, sigma_p_m: float, sigma_v_m_s: float) -> TrackPrediction:
    p0 = model.position_m(np.array([0.0]))[0]
    v = model.position_m(np.array([1.0]))[0] - p0
    return TrackPrediction(Track(p0, v, np.diag([sigma_p_m**2] * 3 + [sigma_v_m_s**2] * 3), 0.0, 5))


@pytest.mark.slow
def test_plan_collects_its_data_even_with_everything_two_sigma_off_and_the_nominal_plan_does_not() -> None:
    mission = Mission.from_file(ROOT / "missions" / "reference.toml")
    nodes, jams = truth_models(mission)
    base = PlanRequest.initial(mission, oracle=True)
    tracked = replace(
        base,
        nodes=tuple(_tracked(n, 5.0, 0.5) for n in nodes),
        jammers=tuple(_tracked(j, 5.0, 0.5) for j in jams),
    )
    required = tracked.remaining_bits
    plans = {}
    for k in (0.0, 2.0):
        m = replace(mission, planner=replace(mission.planner, uncertainty_sigmas=k))
        plans[k] = make_planner("cfc-sca-fast", m).plan(replace(tracked, mission=m))
        assert plans[k].usable
    robust = _worst_bits(tracked, plans[2.0], 2.0)
    nominal = _worst_bits(tracked, plans[0.0], 2.0)
    assert np.all(robust >= 0.95 * required), (robust, required)  # first order at the reference: within 5 %
    assert np.all(nominal < 0.8 * required), nominal  # without the margin the plan counts on the predicted positions
    assert plans[2.0].mission_time_s >= plans[0.0].mission_time_s
