"""Independent checks of plans, written from DESIGN.md with plain numpy.

Nothing here imports the optimizer or the companion's radio/safety code, so a
bug there cannot hide itself: the channel, the motion ground truth, the
integrator and the limits are re-derived from the contract.
"""

from __future__ import annotations

import itertools
import math

import numpy as np

C_M_S = 299_792_458.0


def truth_position(entity: dict, t_s: np.ndarray) -> np.ndarray:
    """Ground truth (T, 3) of a mission node/jammer table at times t (s)."""
    p0 = np.asarray(entity["position_m"], dtype=float)
    t = np.atleast_1d(np.asarray(t_s, dtype=float))
    motion = entity.get("motion", {"kind": "static"})
    kind = motion["kind"]
    if kind == "static":
        return np.tile(p0, (t.size, 1))
    if kind == "constant_velocity":
        return p0 + t[:, None] * np.asarray(motion["velocity_m_s"], dtype=float)
    if kind == "waypoints":
        pts = [p0] + [np.asarray(w, dtype=float) for w in motion["waypoints_m"]]
        if motion.get("loop", False):
            pts.append(p0)
        out = []
        for ti in t:
            s = ti * motion["speed_m_s"]
            legs = [(a, b, float(np.linalg.norm(b - a))) for a, b in itertools.pairwise(pts)]
            total = sum(length for _, _, length in legs)
            if motion.get("loop", False):
                s = s % total
            s = min(s, total)
            for a, b, length in legs:
                if s <= length or length == 0.0:
                    out.append(a + (b - a) * (s / length if length else 0.0))
                    break
                s -= length
            else:
                out.append(pts[-1])
        return np.array(out)
    raise ValueError(kind)


def expected_rate_bps(mission: dict, node_idx: int, uav_m: np.ndarray, t_s: np.ndarray) -> np.ndarray:
    """(B/N) log2(1 + p_n β d_n^-α / (Σ p_j β d_j^-α + σ²)) at true positions."""
    r = mission["radio"]
    beta = (C_M_S / (4 * math.pi * r["carrier_hz"])) ** 2
    sigma2 = 10 ** ((r["noise_psd_dbm_hz"] - 30) / 10) * r["bandwidth_hz"]
    alpha = r["path_loss_exponent"]
    node = mission["nodes"][node_idx]
    d_n = np.linalg.norm(uav_m - truth_position(node, t_s), axis=1)
    signal = node["power_mw"] * 1e-3 * beta * d_n ** (-alpha)
    interference = np.full(len(uav_m), sigma2)
    for jam in mission.get("jammers", []):
        d_j = np.linalg.norm(uav_m - truth_position(jam, t_s), axis=1)
        interference += jam["power_mw"] * 1e-3 * beta * d_j ** (-alpha)
    return r["bandwidth_hz"] / len(mission["nodes"]) * np.log2(1 + signal / interference)


def expected_data_bits(mission: dict, plan: dict) -> dict[str, float]:
    """Σ_k [r ≥ r_min] r δ over slots k = 1..K of a plan JSON, per node."""
    t = np.asarray(plan["t_s"])[1:]
    w = np.asarray(plan["position_m"])[1:]
    out = {}
    for i, node in enumerate(mission["nodes"]):
        rate = expected_rate_bps(mission, i, w, t)
        out[node["id"]] = float(np.sum(np.where(rate >= mission["radio"]["min_rate_bps"], rate, 0.0)) * plan["slot_s"])
    return out


def violations(mission: dict, plan: dict, tol: float = 1e-3) -> list[str]:
    """Every broken constraint of a plan JSON against a mission dict (TOML-loaded)."""
    u = mission["uav"]
    dt = plan["slot_s"]
    p = np.asarray(plan["position_m"])
    v = np.asarray(plan["velocity_m_s"])
    a = np.asarray(plan["acceleration_m_s2"])
    j = np.asarray(plan["jerk_m_s3"])
    t = np.asarray(plan["t_s"])
    bad = []
    if not np.allclose(np.diff(t), dt, atol=1e-9):
        bad.append("time grid is not the slot grid")
    if j.shape[0] != p.shape[0] - 1:
        bad.append("jerk rows != K")
    # states consistent with the jerks: exact constant-jerk step
    p_next = p[:-1] + v[:-1] * dt + a[:-1] * dt**2 / 2 + j * dt**3 / 6
    v_next = v[:-1] + a[:-1] * dt + j * dt**2 / 2
    a_next = a[:-1] + j * dt
    for name, got, want in (("position", p[1:], p_next), ("velocity", v[1:], v_next), ("acceleration", a[1:], a_next)):
        err = float(np.max(np.abs(got - want)))
        if err > 1e-6:
            bad.append(f"{name} inconsistent with jerks by {err:g}")
    if np.linalg.norm(v, axis=1).max() > u["max_speed_m_s"] + tol:
        bad.append(f"speed {np.linalg.norm(v, axis=1).max():.4f}")
    if np.linalg.norm(a, axis=1).max() > u["max_accel_m_s2"] + tol:
        bad.append(f"accel {np.linalg.norm(a, axis=1).max():.4f}")
    if p[:, 2].min() < u["min_alt_m"] - tol or p[:, 2].max() > u["max_alt_m"] + tol:
        bad.append(f"altitude {p[:, 2].min():.3f}..{p[:, 2].max():.3f}")
    (x0, y0), (x1, y1) = u["geofence_m"]
    if p[:, 0].min() < x0 - tol or p[:, 0].max() > x1 + tol or p[:, 1].min() < y0 - tol or p[:, 1].max() > y1 + tol:
        bad.append("geofence")
    safe = mission["planner"]["safe_distance_m"]
    for ob in mission.get("obstacles", []):
        horiz = np.hypot(p[:, 0] - ob["center_m"][0], p[:, 1] - ob["center_m"][1])
        inside = (horiz < ob["radius_m"] + safe - tol) & (p[:, 2] < ob["height_m"] + safe - tol)
        if inside.any():
            bad.append(f"obstacle {ob['id']} at {int(inside.sum())} slots (min {horiz[inside].min():.2f} m)")
    for k, label in ((0, "start"), (-1, "end")):
        if np.linalg.norm(v[k]) > 0.01 or np.linalg.norm(a[k]) > 0.01:
            bad.append(f"not at rest at {label}")
    if np.linalg.norm(p[0] - np.asarray(u["start_m"])) > 0.01:
        bad.append("does not start at start_m")
    if np.linalg.norm(p[-1] - np.asarray(u["end_m"])) > 0.05:
        bad.append("does not end at end_m")
    got = expected_data_bits(mission, plan)
    for node in mission["nodes"]:
        if got[node["id"]] < node["data_bits"] * (1 - 1e-9):
            bad.append(f"node {node['id']} gets {got[node['id']]:.0f} of {node['data_bits']:.0f} bits")
    return bad
