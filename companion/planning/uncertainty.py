"""Prediction uncertainty in the plan: a rate threshold robust to where the node and jammers may be.

The tracker predicts every node and jammer with a position covariance that
grows over the horizon (:mod:`companion.planning.prediction`). The plan uses it
as a worst case at ``k`` standard deviations: at each check point the node is
taken ``k·σ_n(t)`` farther from the UAV and each jammer ``k·σ_j(t)`` nearer
(horizontally: both are on the ground), σ the square root of the largest
eigenvalue of the horizontal covariance. With ``scale = r(nominal) / r(worst)``
at the SCA reference, the subproblem asks for

    r̃(w) ≥ r_min · (1 + margin) · scale     (≈ r(worst) ≥ r_min (1 + margin))

and books data at ``r̃(w) / scale`` (≈ the worst-case rate), so a plan counts
only on slots where the node clears the demodulation threshold even when it
and the jammers sit ``k σ`` on the wrong side of their predictions.
Why a deterministic margin and not a chance constraint: the rate is monotone
in both distances, so the worst case along the line of sight is exact for the
given ``k σ`` ball, needs no sampling and keeps the subproblem convex (scale is
a parameter fixed at the reference, like the rest of the linearisation).

The margin is receding-horizon: σ grows with the prediction's horizon up to
:data:`MARGIN_HORIZON_S` ahead of the plan's start and is held there beyond it.
The plan is replanned every period on fresh reports, so the stretch more than
that far ahead is planned again, with its own margin, long before it is flown;
a margin grown over the whole horizon (a minute and more) would ask the far
end of the plan for a corridor tens of metres wider than the one the vehicle
will face there, and cost mission time for nothing (on the multi-node mission
it cost 8–11 %). An outage still grows the margin: σ at the held horizon grows
with the age of the track. A shift is also capped at :data:`MAX_SHIFT_M`: an
entity not heard of for long would otherwise blow its margin up until no plan
remains; beyond the cap the replanning on fresh reports protects the flight. Obstacles are the
mission's (known exactly), so their distances carry no such margin.
Pure functions: (T,) times, (T, M, 3) ENU metres.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from companion.model import radio
from companion.model.motion import MotionModel
from companion.model.radio import Channel

MAX_SHIFT_M = 30.0
MARGIN_HORIZON_S = 10.0


def horizontal_sigma_m(models: Sequence[MotionModel], t_s: np.ndarray) -> np.ndarray:
    """1σ horizontal position uncertainty of each model at mission times t: (T,) → (T, M) m.

    The square root of the largest eigenvalue of the horizontal 2×2 block of
    the model's ``covariance_m2(t)``; 0 for a model without one (truth, static).
    """
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    out = np.zeros((t.size, len(models)))
    for m, model in enumerate(models):
        cov_fn = getattr(model, "covariance_m2", None)
        if cov_fn is None:
            continue
        cov = np.asarray(cov_fn(t), dtype=float)
        a, b, c = cov[:, 0, 0], cov[:, 0, 1], cov[:, 1, 1]
        out[:, m] = np.sqrt(np.maximum(0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b**2), 0.0))
    return out


def shifts_m(models: Sequence[MotionModel], t_s: np.ndarray, sigmas: float, t0_s: float) -> np.ndarray:
    """Worst-case shift ``min(k σ(min(t, t0 + MARGIN_HORIZON_S)), MAX_SHIFT_M)`` of each model at times t
    of a plan starting at ``t0_s``: (T, M) m."""
    held = np.minimum(np.atleast_1d(np.asarray(t_s, dtype=float)), t0_s + MARGIN_HORIZON_S)
    return np.minimum(sigmas * horizontal_sigma_m(models, held), MAX_SHIFT_M)


def displaced(uav_m: np.ndarray, entity_m: np.ndarray, shift_m: np.ndarray, away: bool) -> np.ndarray:
    """Entities moved horizontally away from (or toward) the UAV by their shift.

    uav_m: (P, 3); entity_m: (P, M, 3); shift_m: (P, M) m. Toward the UAV an
    entity stops under it (its distance cannot drop below the UAV's height
    above it). A UAV straight above an entity pushes it along +x (every
    horizontal direction gives the same distance).
    """
    d = uav_m[:, None, :2] - entity_m[..., :2]  # entity → UAV, horizontal
    dist = np.linalg.norm(d, axis=-1)
    unit = np.where(dist[..., None] > 1e-9, d / np.maximum(dist, 1e-9)[..., None], np.array([1.0, 0.0]))
    step = np.minimum(shift_m, dist) if not away else shift_m
    out = np.array(entity_m, dtype=float, copy=True)
    out[..., :2] += (step if not away else -step)[..., None] * unit
    return out


def worst_rate_bps(
    channel: Channel,
    uav_m: np.ndarray,
    node_m: np.ndarray,
    node_power_w: float,
    jammer_m: np.ndarray,
    jammer_power_w: np.ndarray,
    node_shift_m: np.ndarray,
    jammer_shift_m: np.ndarray,
) -> np.ndarray:
    """One node's expected rate with it and the jammers shifted to the worst case: (P,) bit/s.

    uav_m, node_m: (P, 3); jammer_m: (P, J, 3); node_shift_m: (P,); jammer_shift_m: (P, J) m.
    """
    node_w = displaced(uav_m, node_m[:, None, :], node_shift_m[:, None], away=True)[:, 0, :]
    jam_w = displaced(uav_m, jammer_m, jammer_shift_m, away=False) if jammer_m.size else jammer_m
    return radio.expected_rate_bps(channel, uav_m, node_w, node_power_w, jam_w, jammer_power_w)
