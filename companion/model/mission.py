"""Mission configuration: frozen, validated dataclasses loaded from TOML.

Every field is checked on construction. A bad file raises :class:`MissionError`
whose message names the file, the field and what was expected, in one line.
All positions are in the local ENU frame, metres; powers in the file are mW and
are exposed in watts as ``power_w``.
"""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import numpy as np

#: An enum of a mission field (:meth:`_Reader.choice`).
E = TypeVar("E", bound=enum.Enum)


class MissionError(ValueError):
    """A mission file or mission value is invalid. ``str()`` is one line."""


class MotionKind(enum.Enum):
    STATIC = "static"
    CONSTANT_VELOCITY = "constant_velocity"
    WAYPOINTS = "waypoints"
    RANDOM_WALK = "random_walk"


@dataclass(frozen=True)
class Motion:
    """Ground-truth motion of a node or jammer (used by the sim and the oracle).

    ``velocity_m_s``: (3,) ENU m/s for constant velocity. ``waypoints_m``: (W, 3)
    ENU m, flown at ``speed_m_s``; ``loop`` returns to the start and repeats.
    ``random_walk``: heading random walk at ``speed_m_s`` with
    ``turn_sigma_rad_s`` rad/sqrt(s).
    """

    kind: MotionKind = MotionKind.STATIC
    velocity_m_s: tuple[float, float, float] = (0.0, 0.0, 0.0)
    waypoints_m: tuple[tuple[float, float, float], ...] = ()
    speed_m_s: float = 0.0
    loop: bool = False
    turn_sigma_rad_s: float = 0.0


class LimitPolicy(enum.Enum):
    """What the companion does when the autopilot's speed/acceleration/tilt parameters cannot fly the plan."""

    SET = "set"  # set them for the mission, restore them after landing
    CLAMP = "clamp"  # plan within the stricter of the mission's and the autopilot's limits
    REFUSE = "refuse"  # refuse to start, naming the parameter


class Prediction(enum.Enum):
    """How the companion's tracker predicts nodes and jammers (:mod:`companion.planning.prediction`)."""

    CONSTANT_VELOCITY = "constant_velocity"  # one constant-velocity Kalman filter (the paper's linear model)
    IMM = "imm"  # a bank of constant-velocity, manoeuvring and stationary hypotheses


class VisitingOrder(enum.Enum):
    """How the initial path orders the nodes (:func:`companion.planning.corridor.tour`)."""

    SHORTEST = "shortest"  # the shortest tour through the nodes to the end (the paper's)
    TIMED = "timed"  # the shortest tour unless its rough timeline comes too late for a node another order reaches


class LinkLoss(enum.Enum):
    """What the autopilot does when the companion's setpoints stop (a lost link, a dead companion)."""

    HOLD = "hold"  # stop and hover where it is, for the companion to come back
    LAND = "land"  # land where it is
    RETURN = "return"  # return to home and land


@dataclass(frozen=True)
class AutopilotConfig:
    """``[autopilot]``: how the companion treats the autopilot's limits and a lost link.

    ``link_loss`` is set on the autopilot before flight (its failsafe acts
    without the companion); ``link_loss_timeout_s`` is how long the companion
    waits for a lost link to come back before it gives the mission up.
    """

    limits: LimitPolicy = LimitPolicy.SET
    link_loss: LinkLoss = LinkLoss.HOLD
    link_loss_timeout_s: float = 60.0

    def __post_init__(self) -> None:
        if not self.link_loss_timeout_s > 0.0:
            raise ValueError("autopilot.link_loss_timeout_s must be positive")


@dataclass(frozen=True)
class Origin:
    lat_deg: float = 0.0
    lon_deg: float = 0.0
    alt_m: float = 0.0


@dataclass(frozen=True)
class Uav:
    start_m: tuple[float, float, float]
    end_m: tuple[float, float, float]
    max_speed_m_s: float
    max_accel_m_s2: float
    min_alt_m: float
    max_alt_m: float
    geofence_m: tuple[tuple[float, float], tuple[float, float]]

    def in_geofence(self, x_m: float, y_m: float) -> bool:
        (x0, y0), (x1, y1) = self.geofence_m
        return x0 <= x_m <= x1 and y0 <= y_m <= y1


@dataclass(frozen=True)
class Radio:
    bandwidth_hz: float
    noise_psd_dbm_hz: float
    carrier_hz: float
    path_loss_exponent: float
    rician_k_db: float
    min_rate_bps: float


@dataclass(frozen=True)
class PlannerConfig:
    slot_s: float = 0.1
    replan_period_s: float = 1.0
    safe_distance_m: float = 10.0
    uncertainty_sigmas: float = 0.0  # k: the plan's rate threshold holds with nodes/jammers k σ off (0: off)
    prediction: Prediction = Prediction.CONSTANT_VELOCITY
    visiting_order: VisitingOrder = VisitingOrder.SHORTEST

    def __post_init__(self) -> None:
        if not (math.isfinite(self.uncertainty_sigmas) and 0.0 <= self.uncertainty_sigmas <= 5.0):
            raise ValueError(f"uncertainty_sigmas must be in [0, 5], got {self.uncertainty_sigmas}")


@dataclass(frozen=True)
class Sensing:
    report_rate_hz: float = 2.0
    position_noise_m: float = 2.0
    dropout: float = 0.0


@dataclass(frozen=True)
class Node:
    id: str
    position_m: tuple[float, float, float]
    power_mw: float
    data_bits: float
    motion: Motion = field(default_factory=Motion)

    @property
    def power_w(self) -> float:
        return self.power_mw * 1e-3


@dataclass(frozen=True)
class Jammer:
    id: str
    position_m: tuple[float, float, float]
    power_mw: float
    motion: Motion = field(default_factory=Motion)

    @property
    def power_w(self) -> float:
        return self.power_mw * 1e-3


@dataclass(frozen=True)
class Obstacle:
    """Vertical cylinder standing on the ground; centre (x, y) ENU m."""

    id: str
    center_m: tuple[float, float]
    radius_m: float
    height_m: float


@dataclass(frozen=True)
class Mission:
    name: str
    seed: int
    uav: Uav
    radio: Radio
    planner: PlannerConfig
    nodes: tuple[Node, ...]
    jammers: tuple[Jammer, ...] = ()
    obstacles: tuple[Obstacle, ...] = ()
    origin: Origin = field(default_factory=Origin)
    sensing: Sensing = field(default_factory=Sensing)
    autopilot: AutopilotConfig = field(default_factory=AutopilotConfig)
    source: str = "<mission>"

    def __post_init__(self) -> None:
        _check_geometry(self)

    @classmethod
    def from_file(cls, path: str | Path) -> Mission:
        """Load and validate a TOML mission; raises :class:`MissionError`."""
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise MissionError(f"{path}: cannot read: {exc.strerror}") from None
        try:
            data = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise MissionError(f"{path}: not valid TOML: {exc}") from None
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: dict[str, Any], source: str = "<mission>") -> Mission:
        return _parse_mission(_Reader(source, data, ""))

    def with_node_power(self, power_mw: float) -> Mission:
        """The same mission with every node transmitting at ``power_mw``."""
        if not (math.isfinite(power_mw) and power_mw > 0):
            raise MissionError(f"{self.source}: node power: expected a positive number of mW")
        return replace(self, nodes=tuple(replace(n, power_mw=float(power_mw)) for n in self.nodes))

    def rng(self) -> np.random.Generator:
        """A fresh generator seeded from the mission's ``seed``."""
        return np.random.default_rng(self.seed)

    def node_index(self, node_id: str) -> int:
        for i, node in enumerate(self.nodes):
            if node.id == node_id:
                return i
        raise KeyError(node_id)


# --------------------------------------------------------------------------- parsing


class _Reader:
    """Typed access to a TOML table that names the field in every error."""

    def __init__(self, source: str, data: Any, path: str) -> None:
        self.source, self.data, self.path = source, data, path
        if not isinstance(data, dict):
            self.fail("expected a table")

    def fail(self, what: str, key: str | None = None) -> NoReturn:
        name = self._name(key) if key is not None else (self.path or "mission")
        raise MissionError(f"{self.source}: {name}: {what}")

    def _name(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def has(self, key: str) -> bool:
        return key in self.data

    def raw(self, key: str, default: Any = ...) -> Any:
        if key not in self.data:
            if default is ...:
                self.fail("missing field", key)
            return default
        return self.data[key]

    def table(self, key: str, optional: bool = False) -> _Reader | None:
        if key not in self.data:
            if optional:
                return None
            self.fail("missing table", key)
        return _Reader(self.source, self.data[key], self._name(key))

    def tables(self, key: str) -> list[_Reader]:
        items = self.raw(key, [])
        if not isinstance(items, list):
            self.fail("expected an array of tables", key)
        return [_Reader(self.source, item, f"{self._name(key)}[{i}]") for i, item in enumerate(items)]

    def string(self, key: str, default: Any = ...) -> str:
        value = self.raw(key, default)
        if not isinstance(value, str) or not value:
            self.fail("expected a non-empty string", key)
        return value

    def choice(self, key: str, kind: type[E], default: E) -> E:
        """The member of the enum ``kind`` named by the string at ``key`` (``default`` when absent)."""
        name = self.string(key, default.value)
        try:
            return kind(name)
        except ValueError:
            self.fail(f"expected one of {', '.join(k.value for k in kind)}, not {name!r}", key)

    def integer(self, key: str, default: Any = ...) -> int:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, int):
            self.fail(f"expected an integer, got {value!r}", key)
        return value

    def boolean(self, key: str, default: Any = ...) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            self.fail(f"expected true or false, got {value!r}", key)
        return value

    def number(
        self, key: str, default: Any = ..., lo: float | None = None, hi: float | None = None, strict_lo: bool = False
    ) -> float:
        value = self.raw(key, default)
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.fail(f"expected a finite number, got {value!r}", key)
        value = float(value)
        if lo is not None and (value < lo or (strict_lo and value == lo)):
            self.fail(f"expected a number {'>' if strict_lo else '>='} {lo:g}, got {value:g}", key)
        if hi is not None and value > hi:
            self.fail(f"expected a number <= {hi:g}, got {value:g}", key)
        return value

    def vector(self, key: str, n: int, default: Any = ...) -> tuple[float, ...]:
        value = self.raw(key, default)
        if (
            not isinstance(value, list)
            or len(value) != n
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) for v in value)
        ):
            self.fail(f"expected an array of {n} finite numbers, got {value!r}", key)
        return tuple(float(v) for v in value)

    def reject_unknown(self, allowed: set[str]) -> None:
        for key in self.data:
            if key not in allowed:
                self.fail(f"unknown field (expected one of {', '.join(sorted(allowed))})", key)


def _parse_motion(r: _Reader | None) -> Motion:
    if r is None:
        return Motion()
    kind_name = r.string("kind")
    try:
        kind = MotionKind(kind_name)
    except ValueError:
        kinds = ", ".join(k.value for k in MotionKind)
        r.fail(f"unknown motion kind {kind_name!r} (expected one of {kinds})", "kind")
    if kind is MotionKind.STATIC:
        r.reject_unknown({"kind"})
        return Motion(kind)
    if kind is MotionKind.CONSTANT_VELOCITY:
        r.reject_unknown({"kind", "velocity_m_s"})
        return Motion(kind, velocity_m_s=r.vector("velocity_m_s", 3))  # type: ignore[arg-type]
    if kind is MotionKind.WAYPOINTS:
        r.reject_unknown({"kind", "waypoints_m", "speed_m_s", "loop"})
        raw = r.raw("waypoints_m")
        if not isinstance(raw, list) or not raw:
            r.fail("expected a non-empty array of [x, y, z] points", "waypoints_m")
        sub = _Reader(r.source, {str(i): v for i, v in enumerate(raw)}, f"{r.path}.waypoints_m")
        points = tuple(sub.vector(str(i), 3) for i in range(len(raw)))
        return Motion(
            kind,
            waypoints_m=points,  # type: ignore[arg-type]
            speed_m_s=r.number("speed_m_s", lo=0.0, strict_lo=True),
            loop=r.boolean("loop", False),
        )
    r.reject_unknown({"kind", "speed_m_s", "turn_sigma_rad_s"})
    return Motion(
        kind,
        speed_m_s=r.number("speed_m_s", lo=0.0),
        turn_sigma_rad_s=r.number("turn_sigma_rad_s", 0.0, lo=0.0),
    )


def _parse_mission(r: _Reader) -> Mission:
    r.reject_unknown(
        {"name", "seed", "origin", "uav", "radio", "planner", "sensing", "autopilot", "nodes", "jammers", "obstacles"}
    )
    ap = r.table("autopilot", optional=True)
    autopilot = AutopilotConfig()
    if ap is not None:
        ap.reject_unknown({"limits", "link_loss", "link_loss_timeout_s"})
        policy = ap.choice("limits", LimitPolicy, LimitPolicy.SET)
        link_loss = ap.choice("link_loss", LinkLoss, LinkLoss.HOLD)
        timeout_s = ap.number("link_loss_timeout_s", 60.0, lo=1.0, hi=3600.0)
        autopilot = AutopilotConfig(policy, link_loss, timeout_s)
    o = r.table("origin", optional=True)
    origin = Origin()
    if o is not None:
        o.reject_unknown({"lat_deg", "lon_deg", "alt_m"})
        origin = Origin(
            o.number("lat_deg", 0.0, lo=-90.0, hi=90.0),
            o.number("lon_deg", 0.0, lo=-180.0, hi=180.0),
            o.number("alt_m", 0.0),
        )
    u = r.table("uav")
    assert u is not None
    u.reject_unknown({"start_m", "end_m", "max_speed_m_s", "max_accel_m_s2", "min_alt_m", "max_alt_m", "geofence_m"})
    fence_raw = u.raw("geofence_m")
    if not isinstance(fence_raw, list) or len(fence_raw) != 2:
        u.fail("expected [[xmin, ymin], [xmax, ymax]]", "geofence_m")
    fr = _Reader(r.source, {"min": fence_raw[0], "max": fence_raw[1]}, "uav.geofence_m")
    fence = (fr.vector("min", 2), fr.vector("max", 2))
    if not (fence[0][0] < fence[1][0] and fence[0][1] < fence[1][1]):
        u.fail("expected xmin < xmax and ymin < ymax", "geofence_m")
    uav = Uav(
        start_m=u.vector("start_m", 3),  # type: ignore[arg-type]
        end_m=u.vector("end_m", 3),  # type: ignore[arg-type]
        max_speed_m_s=u.number("max_speed_m_s", lo=0.0, strict_lo=True),
        max_accel_m_s2=u.number("max_accel_m_s2", lo=0.0, strict_lo=True),
        min_alt_m=u.number("min_alt_m", lo=0.0),
        max_alt_m=u.number("max_alt_m", lo=0.0, strict_lo=True),
        geofence_m=fence,  # type: ignore[arg-type]
    )
    if uav.min_alt_m >= uav.max_alt_m:
        u.fail("expected min_alt_m < max_alt_m", "max_alt_m")
    a = r.table("radio")
    assert a is not None
    a.reject_unknown(
        {"bandwidth_hz", "noise_psd_dbm_hz", "carrier_hz", "path_loss_exponent", "rician_k_db", "min_rate_bps"}
    )
    radio = Radio(
        bandwidth_hz=a.number("bandwidth_hz", lo=0.0, strict_lo=True),
        noise_psd_dbm_hz=a.number("noise_psd_dbm_hz", lo=-250.0, hi=0.0),
        carrier_hz=a.number("carrier_hz", lo=0.0, strict_lo=True),
        path_loss_exponent=a.number("path_loss_exponent", lo=1.0, hi=6.0),
        rician_k_db=a.number("rician_k_db", lo=-30.0, hi=40.0),
        min_rate_bps=a.number("min_rate_bps", lo=0.0),
    )
    p = r.table("planner", optional=True)
    planner = PlannerConfig()
    if p is not None:
        p.reject_unknown(
            {"slot_s", "replan_period_s", "safe_distance_m", "uncertainty_sigmas", "prediction", "visiting_order"}
        )
        prediction = p.choice("prediction", Prediction, Prediction.CONSTANT_VELOCITY)
        visiting_order = p.choice("visiting_order", VisitingOrder, VisitingOrder.SHORTEST)
        planner = PlannerConfig(
            slot_s=p.number("slot_s", 0.1, lo=0.0, strict_lo=True, hi=10.0),
            replan_period_s=p.number("replan_period_s", 1.0, lo=0.0, strict_lo=True),
            safe_distance_m=p.number("safe_distance_m", 10.0, lo=0.0),
            uncertainty_sigmas=p.number("uncertainty_sigmas", 0.0, lo=0.0, hi=5.0),
            prediction=prediction,
            visiting_order=visiting_order,
        )
    s = r.table("sensing", optional=True)
    sensing = Sensing()
    if s is not None:
        s.reject_unknown({"report_rate_hz", "position_noise_m", "dropout"})
        sensing = Sensing(
            report_rate_hz=s.number("report_rate_hz", 2.0, lo=0.0, strict_lo=True),
            position_noise_m=s.number("position_noise_m", 2.0, lo=0.0),
            dropout=s.number("dropout", 0.0, lo=0.0, hi=1.0),
        )
    nodes = []
    for t in r.tables("nodes"):
        t.reject_unknown({"id", "position_m", "power_mw", "data_bits", "motion"})
        nodes.append(
            Node(
                id=t.string("id"),
                position_m=t.vector("position_m", 3),  # type: ignore[arg-type]
                power_mw=t.number("power_mw", lo=0.0, strict_lo=True),
                data_bits=t.number("data_bits", lo=0.0),
                motion=_parse_motion(t.table("motion", optional=True)),
            )
        )
    if not nodes:
        r.fail("expected at least one [[nodes]] entry", "nodes")
    jammers = []
    for t in r.tables("jammers"):
        t.reject_unknown({"id", "position_m", "power_mw", "motion"})
        jammers.append(
            Jammer(
                id=t.string("id"),
                position_m=t.vector("position_m", 3),  # type: ignore[arg-type]
                power_mw=t.number("power_mw", lo=0.0),
                motion=_parse_motion(t.table("motion", optional=True)),
            )
        )
    obstacles = []
    for t in r.tables("obstacles"):
        t.reject_unknown({"id", "center_m", "radius_m", "height_m"})
        obstacles.append(
            Obstacle(
                id=t.string("id"),
                center_m=t.vector("center_m", 2),  # type: ignore[arg-type]
                radius_m=t.number("radius_m", lo=0.0, strict_lo=True),
                height_m=t.number("height_m", lo=0.0, strict_lo=True),
            )
        )
    for kind, items in (("nodes", nodes), ("jammers", jammers), ("obstacles", obstacles)):
        ids = [x.id for x in items]
        dup = {i for i in ids if ids.count(i) > 1}
        if dup:
            r.fail(f"duplicate id {sorted(dup)[0]!r}", kind)
    return Mission(
        name=r.string("name"),
        seed=r.integer("seed", 0),
        uav=uav,
        radio=radio,
        planner=planner,
        nodes=tuple(nodes),
        jammers=tuple(jammers),
        obstacles=tuple(obstacles),
        origin=origin,
        sensing=sensing,
        autopilot=autopilot,
        source=r.source,
    )


def _check_geometry(m: Mission) -> None:
    src = m.source
    for label, point in (("uav.start_m", m.uav.start_m), ("uav.end_m", m.uav.end_m)):
        x, y, z = point
        if not m.uav.in_geofence(x, y):
            raise MissionError(f"{src}: {label}: {list(point)} is outside uav.geofence_m")
        if not (m.uav.min_alt_m <= z <= m.uav.max_alt_m):
            raise MissionError(
                f"{src}: {label}: altitude {z:g} m is outside [min_alt_m, max_alt_m] = "
                f"[{m.uav.min_alt_m:g}, {m.uav.max_alt_m:g}]"
            )
        for i, ob in enumerate(m.obstacles):
            d = math.hypot(x - ob.center_m[0], y - ob.center_m[1])
            clear = ob.radius_m + m.planner.safe_distance_m
            if d < clear and z < ob.height_m + m.planner.safe_distance_m:
                raise MissionError(
                    f"{src}: {label}: inside obstacles[{i}] ({ob.id!r}) plus the safe distance "
                    f"({d:.1f} m from its axis, needs {clear:g} m)"
                )
