"""Random missions for Monte Carlo campaigns (``corridor campaign random``).

:func:`draw` makes mission ``k`` of a campaign seeded ``seed`` (the generator of
``numpy.random.SeedSequence([seed, k])``, so each mission is reproducible alone
and the set does not depend on how many are drawn). The distribution:

- geofence ``[[-100, -H/2], [W, H/2]]`` m, W ~ U(800, 2000), H ~ U(500, 1400);
  start ``(0, y, z)`` and end ``(W - 100, y', z')`` with y, y' ~ U(-H/4, H/4) and
  z, z' ~ U(30, 80) m; speed 25 m/s, acceleration 5 m/s², altitude band 10 m to
  U(100, 200) m; the paper's radio (Table 1), slots of 0.1 s, replans every 1 s,
  safety distance 10 m; reports at 2 Hz with 2 m noise and no dropout;
- 1–5 nodes, each at a uniform point of the geofence 100 m inside its edges, power
  U(50, 1000) mW, data U(50, 500) kbit;
- 0–4 jammers, uniform in the geofence, power U(200, 1500) mW;
- each node's and jammer's motion one of the four kinds, uniformly: static;
  constant velocity (speed U(0.5, 3) m/s, uniform heading); waypoints (2–3 points
  within 150 m, speed U(1, 3) m/s, looping); random walk (speed U(0.5, 2) m/s,
  ``turn_sigma_rad_s`` U(0.05, 0.3));
- 0–6 obstacles, radius U(15, 50) m, height U(40, 250) m (some higher than the
  ceiling: those must be flown round), centred in the geofence 60 m inside its
  edges, none within radius + safety + 30 m of the start or the end (so a path
  exists: cylinders this small cannot wall off a geofence this wide).
"""

from __future__ import annotations

from typing import Any

import numpy as np

#: The paper's radio (Table 1), as in missions/reference.toml.
RADIO = {
    "bandwidth_hz": 10e3,
    "noise_psd_dbm_hz": -169.0,
    "carrier_hz": 2e9,
    "path_loss_exponent": 2.0,
    "rician_k_db": 10.0,
    "min_rate_bps": 2400.0,
}
MOTION_KINDS = ("static", "constant_velocity", "waypoints", "random_walk")


def rng_for(seed: int, k: int) -> np.random.Generator:
    """The generator of mission ``k`` of a campaign seeded ``seed``."""
    return np.random.default_rng(np.random.SeedSequence([seed, k]))


def _r(x: float) -> float:
    return round(float(x), 1)


def _point(rng: np.random.Generator, lo: tuple[float, float], hi: tuple[float, float], margin: float) -> list[float]:
    return [_r(rng.uniform(lo[0] + margin, hi[0] - margin)), _r(rng.uniform(lo[1] + margin, hi[1] - margin)), 0.0]


def _motion(rng: np.random.Generator, at: list[float]) -> dict[str, Any]:
    kind = MOTION_KINDS[int(rng.integers(len(MOTION_KINDS)))]
    if kind == "static":
        return {"kind": kind}
    if kind == "constant_velocity":
        speed, heading = rng.uniform(0.5, 3.0), rng.uniform(0.0, 2 * np.pi)
        return {"kind": kind, "velocity_m_s": [_r(speed * np.cos(heading)), _r(speed * np.sin(heading)), 0.0]}
    if kind == "waypoints":
        n = int(rng.integers(2, 4))
        offsets = rng.uniform(-150.0, 150.0, size=(n, 2))
        points = [[_r(at[0] + dx), _r(at[1] + dy), 0.0] for dx, dy in offsets]
        return {"kind": kind, "waypoints_m": points, "speed_m_s": _r(rng.uniform(1.0, 3.0)), "loop": True}
    return {
        "kind": kind,
        "speed_m_s": _r(rng.uniform(0.5, 2.0)),
        "turn_sigma_rad_s": round(float(rng.uniform(0.05, 0.3)), 3),
    }


def draw(seed: int, k: int) -> dict[str, Any]:
    """Mission ``k`` of the campaign seeded ``seed``, as the dict a mission TOML file holds."""
    rng = rng_for(seed, k)
    width, height = _r(rng.uniform(800.0, 2000.0)), _r(rng.uniform(500.0, 1400.0))
    lo, hi = (-100.0, -height / 2), (width, height / 2)
    start = [0.0, _r(rng.uniform(-height / 4, height / 4)), _r(rng.uniform(30.0, 80.0))]
    end = [_r(width - 100.0), _r(rng.uniform(-height / 4, height / 4)), _r(rng.uniform(30.0, 80.0))]
    mission: dict[str, Any] = {
        "name": f"random-{seed}-{k:04d}",
        "seed": int(rng.integers(2**31)),
        "origin": {"lat_deg": 32.06, "lon_deg": 118.79, "alt_m": 10.0},
        "uav": {
            "start_m": start,
            "end_m": end,
            "max_speed_m_s": 25.0,
            "max_accel_m_s2": 5.0,
            "min_alt_m": 10.0,
            "max_alt_m": _r(rng.uniform(100.0, 200.0)),
            "geofence_m": [[lo[0], _r(lo[1])], [hi[0], _r(hi[1])]],
        },
        "radio": dict(RADIO),
        "planner": {"slot_s": 0.1, "replan_period_s": 1.0, "safe_distance_m": 10.0},
        "sensing": {"report_rate_hz": 2.0, "position_noise_m": 2.0, "dropout": 0.0},
    }
    nodes = []
    for i in range(int(rng.integers(1, 6))):
        at = _point(rng, lo, hi, 100.0)
        nodes.append(
            {
                "id": f"n{i + 1}",
                "position_m": at,
                "power_mw": _r(rng.uniform(50.0, 1000.0)),
                "data_bits": _r(rng.uniform(50e3, 500e3)),
                "motion": _motion(rng, at),
            }
        )
    mission["nodes"] = nodes
    jammers = []
    for j in range(int(rng.integers(0, 5))):
        at = _point(rng, lo, hi, 0.0)
        power = _r(rng.uniform(200.0, 1500.0))
        jammers.append({"id": f"j{j + 1}", "position_m": at, "power_mw": power, "motion": _motion(rng, at)})
    if jammers:
        mission["jammers"] = jammers
    obstacles: list[dict[str, Any]] = []
    safe = mission["planner"]["safe_distance_m"]
    for _ in range(int(rng.integers(0, 7))):
        for _attempt in range(20):
            radius = _r(rng.uniform(15.0, 50.0))
            center = _point(rng, lo, hi, 60.0)[:2]
            clear = radius + safe + 30.0
            if all(np.hypot(center[0] - p[0], center[1] - p[1]) > clear for p in (start, end)) and all(
                np.hypot(center[0] - o["center_m"][0], center[1] - o["center_m"][1]) > radius + o["radius_m"] + 2 * safe
                for o in obstacles
            ):
                obstacles.append(
                    {
                        "id": f"o{len(obstacles) + 1}",
                        "center_m": center,
                        "radius_m": radius,
                        "height_m": _r(rng.uniform(40.0, 250.0)),
                    }
                )
                break
    if obstacles:
        mission["obstacles"] = obstacles
    return mission
