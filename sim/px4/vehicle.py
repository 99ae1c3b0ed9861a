"""A lightweight multirotor: pure physics and a PX4-like position controller.

Physics (``step``): a point mass driven by a thrust vector whose direction and
magnitude follow the command with a first-order attitude response, bounded by a
tilt limit and a thrust-to-weight ratio; gravity, linear drag, ground contact,
and a battery that drains with thrust power. Everything in ENU, SI units.

Controller (``control``): PX4's cascade — position error → velocity setpoint
(plus feed-forward), velocity error → acceleration setpoint (plus feed-forward
and an integrator with anti-windup) → thrust vector; the velocity setpoint is
held to the speed limit and to what the acceleration limit can stop in, and the
acceleration setpoint to the acceleration limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from companion.model.frames import yaw_enu_to_ned

GRAVITY_M_S2 = 9.80665
UP = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class VehicleParams:
    max_tilt_rad: float = math.radians(45.0)
    thrust_to_weight: float = 2.2
    drag_per_s: float = 0.05
    attitude_tau_s: float = 0.05
    hover_power_w: float = 180.0
    battery_wh: float = 100.0
    battery_cells: int = 4
    wind_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)  # ENU; drag acts on the airspeed


@dataclass(frozen=True)
class VehicleState:
    """Position (m), velocity (m/s), specific thrust (m/s², thrust/mass), all (3,) float arrays, ENU."""

    position_m: np.ndarray
    velocity_m_s: np.ndarray
    thrust_m_s2: np.ndarray
    yaw_rad: float = 0.0  # ENU, from east, counter-clockwise
    on_ground: bool = True
    ground_z_m: float = 0.0
    energy_used_j: float = 0.0

    @classmethod
    def landed(cls, position_m: np.ndarray | tuple[float, ...], ground_z_m: float = 0.0) -> VehicleState:
        p = np.asarray(position_m, dtype=float).copy()
        p[2] = ground_z_m
        return cls(p, np.zeros(3), np.zeros(3), 0.0, True, ground_z_m, 0.0)

    @property
    def acceleration_m_s2(self) -> np.ndarray:
        """Acceleration implied by thrust, gravity and drag (zero on the ground)."""
        if self.on_ground:
            return np.zeros(3)
        return self.thrust_m_s2 - GRAVITY_M_S2 * UP

    def attitude_ned_rad(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) of the body (FRD) in NED, from the thrust direction."""
        yaw_ned = yaw_enu_to_ned(self.yaw_rad)
        f = self.thrust_m_s2
        norm = _norm(f)
        if norm < 1e-6:
            return 0.0, 0.0, yaw_ned
        up_ned = np.array([f[1], f[0], -f[2]]) / norm  # thrust points along −z_body
        zb = -up_ned
        c, s = math.cos(-yaw_ned), math.sin(-yaw_ned)
        bx, by, bz = c * zb[0] - s * zb[1], s * zb[0] + c * zb[1], zb[2]
        roll = math.asin(max(-1.0, min(1.0, -by)))
        pitch = math.atan2(bx, bz)
        return roll, pitch, yaw_ned


@dataclass(frozen=True)
class ThrustCommand:
    thrust_m_s2: np.ndarray  # desired specific thrust (3,) ENU
    yaw_rad: float = 0.0


def _norm(v: np.ndarray) -> float:
    """Euclidean norm of a (3,) vector: what ``np.linalg.norm`` computes (√(v·v)), without its overhead."""
    return math.sqrt(float(v.dot(v)))


Vec3 = tuple[float, float, float]


def _xyz(v: np.ndarray | tuple[float, ...]) -> Vec3:
    """A (3,) vector as three Python floats: the physics and the controller run at 250 Hz on them, where numpy's
    per-call overhead on (3,) arrays was most of their time."""
    x, y, z = np.asarray(v, dtype=float).tolist()
    return x, y, z


def _limited(f: Vec3, params: VehicleParams) -> Vec3:
    fx, fy, fz = f
    f_max = params.thrust_to_weight * GRAVITY_M_S2
    fz = min(max(fz, 0.0), f_max)
    horiz = math.hypot(fx, fy)
    h_max = min(fz * math.tan(params.max_tilt_rad), math.sqrt(max(f_max**2 - fz**2, 0.0)))
    if horiz > h_max:
        scale = h_max / horiz
        fx, fy = fx * scale, fy * scale
    return fx, fy, fz


def limit_thrust(thrust_m_s2: np.ndarray, params: VehicleParams) -> np.ndarray:
    """The thrust vector within the tilt and thrust limits (keeps the vertical part)."""
    return np.array(_limited(_xyz(thrust_m_s2), params))


def power_w(state: VehicleState, params: VehicleParams) -> float:
    """Electrical power drawn, W (hover power scaled by (thrust / weight)^1.5)."""
    ratio = _norm(state.thrust_m_s2) / GRAVITY_M_S2
    return params.hover_power_w * ratio**1.5 + 5.0


def step(state: VehicleState, command: ThrustCommand, params: VehicleParams, dt_s: float) -> VehicleState:
    """Advance the vehicle by dt (pure)."""
    dx, dy, dz = _limited(command.thrust_m_s2.tolist(), params)
    blend = 1.0 - math.exp(-dt_s / params.attitude_tau_s)
    tx, ty, tz = state.thrust_m_s2.tolist()
    fx, fy, fz = tx + (dx - tx) * blend, ty + (dy - ty) * blend, tz + (dz - tz) * blend
    vx, vy, vz = state.velocity_m_s.tolist()
    wx, wy, wz = params.wind_m_s
    k = params.drag_per_s
    vx, vy, vz = (
        vx + (fx - k * (vx - wx)) * dt_s,
        vy + (fy - k * (vy - wy)) * dt_s,
        vz + (fz - GRAVITY_M_S2 - k * (vz - wz)) * dt_s,
    )
    px, py, pz = state.position_m.tolist()
    px, py, pz = px + vx * dt_s, py + vy * dt_s, pz + vz * dt_s
    on_ground = False
    if pz <= state.ground_z_m:
        pz = state.ground_z_m
        if vz <= 0.0:
            vx = vy = vz = 0.0
            on_ground = fz <= GRAVITY_M_S2
    energy = state.energy_used_j + power_w(state, params) * dt_s
    return VehicleState(
        np.array((px, py, pz)),
        np.array((vx, vy, vz)),
        np.array((fx, fy, fz)),
        command.yaw_rad,
        on_ground,
        state.ground_z_m,
        energy,
    )


# ------------------------------------------------------------------ controller


@dataclass(frozen=True)
class Setpoint:
    """What the autopilot tracks, ENU. ``None`` fields are not controlled."""

    position_m: np.ndarray | None = None
    velocity_m_s: np.ndarray | None = None
    acceleration_m_s2: np.ndarray | None = None
    yaw_rad: float | None = None
    yaw_rate_rad_s: float | None = None  # used when yaw_rad is None


@dataclass(frozen=True)
class Limits:
    max_speed_m_s: float = 25.0
    max_accel_m_s2: float = 5.0
    max_climb_m_s: float | None = None  # e.g. take-off and landing speeds
    max_descent_m_s: float | None = None


@dataclass(frozen=True)
class ControllerState:
    integral_m_s2: np.ndarray = field(default_factory=lambda: np.zeros(3))


@dataclass(frozen=True)
class Gains:
    position_per_s: float = 1.2
    velocity_per_s: float = 2.5
    velocity_integral_per_s2: float = 0.4
    stop_accel_fraction: float = 0.9


def control(
    state: VehicleState,
    sp: Setpoint,
    limits: Limits,
    ctrl: ControllerState,
    params: VehicleParams,
    dt_s: float,
    gains: Gains = Gains(),
) -> tuple[ThrustCommand, ControllerState]:
    """One step of the cascaded position/velocity controller (pure)."""
    sx, sy, sz = (0.0, 0.0, 0.0) if sp.velocity_m_s is None else _xyz(sp.velocity_m_s)
    if sp.position_m is not None:
        tx, ty, tz = _xyz(sp.position_m)
        px, py, pz = state.position_m.tolist()
        ex, ey, ez = tx - px, ty - py, tz - pz
        dist = math.sqrt(ex * ex + ey * ey + ez * ez)
        if dist > 1e-9:
            stop = math.sqrt(2.0 * gains.stop_accel_fraction * limits.max_accel_m_s2 * dist)
            gain = min(gains.position_per_s * dist, stop)
            sx, sy, sz = sx + ex / dist * gain, sy + ey / dist * gain, sz + ez / dist * gain
    speed = math.sqrt(sx * sx + sy * sy + sz * sz)
    if speed > limits.max_speed_m_s:
        scale = limits.max_speed_m_s / speed
        sx, sy, sz = sx * scale, sy * scale, sz * scale
    if limits.max_climb_m_s is not None:
        sz = min(sz, limits.max_climb_m_s)
    if limits.max_descent_m_s is not None:
        sz = max(sz, -limits.max_descent_m_s)
    fx, fy, fz = (0.0, 0.0, 0.0) if sp.acceleration_m_s2 is None else _xyz(sp.acceleration_m_s2)
    vx, vy, vz = state.velocity_m_s.tolist()
    ix, iy, iz = ctrl.integral_m_s2.tolist()
    kv = gains.velocity_per_s
    evx, evy, evz = sx - vx, sy - vy, sz - vz
    ax, ay, az = fx + kv * evx + ix, fy + kv * evy + iy, fz + kv * evz + iz
    norm = math.sqrt(ax * ax + ay * ay + az * az)
    saturated = norm > limits.max_accel_m_s2
    if saturated:
        scale = limits.max_accel_m_s2 / norm
        ax, ay, az = ax * scale, ay * scale, az * scale
    v_now = math.sqrt(vx * vx + vy * vy + vz * vz)
    if v_now > 1e-6:  # speed governor: never accelerate along the velocity past the speed limit
        lx, ly, lz = vx / v_now, vy / v_now, vz / v_now
        a_along = ax * lx + ay * ly + az * lz
        cap = kv * (limits.max_speed_m_s - v_now)
        if a_along > cap:
            cut = a_along - cap
            ax, ay, az = ax - cut * lx, ay - cut * ly, az - cut * lz
    integral = ctrl.integral_m_s2
    if not saturated and not state.on_ground:  # anti-windup: integrate only when not saturated
        ki = gains.velocity_integral_per_s2
        integral = np.array(
            (
                min(max(ix + ki * evx * dt_s, -2.0), 2.0),
                min(max(iy + ki * evy * dt_s, -2.0), 2.0),
                min(max(iz + ki * evz * dt_s, -2.0), 2.0),
            )
        )
    k = params.drag_per_s
    thrust = np.array((ax + k * vx, ay + k * vy, az + GRAVITY_M_S2 + k * vz))
    if sp.yaw_rad is not None:
        yaw = float(sp.yaw_rad)
    elif sp.yaw_rate_rad_s is not None:
        yaw = state.yaw_rad + float(sp.yaw_rate_rad_s) * dt_s
    else:
        yaw = state.yaw_rad
    return ThrustCommand(thrust, yaw), ControllerState(integral)


def idle() -> ThrustCommand:
    """Motors at rest (disarmed)."""
    return ThrustCommand(np.zeros(3))
