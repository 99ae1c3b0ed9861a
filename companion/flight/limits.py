"""The autopilot's own limits against the mission's: read, then set, clamp to, or refuse.

Before flight the companion reads the profile's speed, acceleration and tilt
parameters (and those its loss behaviour depends on) and applies the mission's
``[autopilot] limits`` policy:

- ``set``: raise every parameter that would cap the plan to what the plan needs
  (speeds × 1.1 for feedback headroom) and set the required ones; the original
  values are restored after landing (:func:`restore`).
- ``clamp``: plan within the stricter of the mission's and the autopilot's
  limits. The planner has one speed bound, so the slowest of the horizontal,
  climb and descent limits bounds the speed; the tilt bounds the acceleration.
- ``refuse``: refuse to start, with a one-line reason naming the parameter.

:func:`assess` and :func:`clamped_uav` are pure; :func:`prepare` and
:func:`restore` drive a :class:`~companion.flight.link.VehicleLink` with the
clock passed in.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

from companion.flight.autopilots import G_M_S2, AutopilotProfile, Limit, LimitParam, RequiredParam
from companion.model.mission import LimitPolicy, LinkLoss, Mission, Uav

log = logging.getLogger(__name__)

REAL32 = 9  # MAV_PARAM_TYPE_REAL32

SPEED_HEADROOM = 1.1  # set speed limits this far above the plan's, as PX4's defaults sit above their cruise


class LimitsRefused(RuntimeError):
    """The autopilot cannot fly the plan under the chosen policy; the message names the parameter."""


class NoAutopilot(RuntimeError):
    """No autopilot HEARTBEAT within the wait."""


@dataclass(frozen=True)
class Shortfall:
    """One parameter whose value (SI, degrees for tilt) is below what the plan needs."""

    name: str
    what: str
    value_si: float
    needed_si: float
    unit: str

    def line(self) -> str:
        return (
            f"{self.name} = {self.value_si:g} {self.unit} is below the plan's {self.what} "
            f"{self.needed_si:.3g} {self.unit}"
        )


def needed_si(limit: Limit, uav: Uav) -> float:
    """What ``uav``'s plan needs of a limit (SI; tilt in degrees: twice the plan's acceleration, for drag)."""
    if limit is Limit.TILT:
        return math.degrees(math.atan(2.0 * uav.max_accel_m_s2 / G_M_S2))
    if limit is Limit.HORIZONTAL_ACCEL:
        return uav.max_accel_m_s2
    return uav.max_speed_m_s


def _unit(limit: Limit) -> str:
    return {Limit.TILT: "°", Limit.HORIZONTAL_ACCEL: "m/s²"}.get(limit, "m/s")


def assess(profile: AutopilotProfile, raw: dict[str, float], uav: Uav) -> list[Shortfall]:
    """Limit parameters (raw values by name) that would cap a plan at ``uav``'s limits."""
    out = []
    for p in profile.limit_params:
        value = p.si(raw[p.name])
        need = needed_si(p.limit, uav)
        if value < need - 1e-6:
            out.append(Shortfall(p.name, p.limit.value, value, need, _unit(p.limit)))
    return out


def wrong_required(
    profile: AutopilotProfile, raw: dict[str, float], link_loss: LinkLoss = LinkLoss.HOLD
) -> list[RequiredParam]:
    return [r for r in profile.required_params(link_loss) if raw.get(r.name) != r.value]


def clamped_uav(profile: AutopilotProfile, raw: dict[str, float], uav: Uav) -> Uav:
    """``uav`` with its speed and acceleration within the autopilot's (tilt → acceleration by the same rule)."""
    speed, accel = uav.max_speed_m_s, uav.max_accel_m_s2
    for p in profile.limit_params:
        value = p.si(raw[p.name])
        if p.limit is Limit.TILT:
            accel = min(accel, 0.5 * G_M_S2 * math.tan(math.radians(min(value, 89.0))))
        elif p.limit is Limit.HORIZONTAL_ACCEL:
            accel = min(accel, value)
        else:
            speed = min(speed, value)
    if speed <= 0.0 or accel <= 0.0:
        raise LimitsRefused(f"the autopilot's limits leave no speed or acceleration (speed {speed}, accel {accel})")
    return replace(uav, max_speed_m_s=speed, max_accel_m_s2=accel)


def target_raw(param: LimitParam, uav: Uav) -> float:
    need = needed_si(param.limit, uav)
    if param.limit not in (Limit.TILT, Limit.HORIZONTAL_ACCEL):
        need *= SPEED_HEADROOM
    return param.raw(need)


@dataclass
class Prepared:
    """The mission to fly (limits possibly clamped) and the parameters to restore after landing."""

    mission: Mission
    restore: dict[str, tuple[float, int]]
    notes: list[str]


class Driver:
    """Reads and sets parameters through a link, polling it on the clock passed in (also corridor preflight's)."""

    def __init__(self, link: object, clock: Callable[[], float], sleep: Callable[[float], None]) -> None:
        self.link, self.clock, self.sleep = link, clock, sleep

    def wait(self, until: Callable[[], bool], timeout_s: float) -> bool:
        deadline = self.clock() + timeout_s
        while self.clock() < deadline:
            self.link.poll(self.clock())  # type: ignore[attr-defined]
            if until():
                return True
            self.sleep(0.01)
        return False

    def read(self, names: list[str], timeout_s: float = 6.0, required: bool = True) -> dict[str, float]:
        """The parameters' values; a name that gets no answer raises :class:`LimitsRefused`, or with
        ``required=False`` is left out."""
        link = self.link
        out: dict[str, float] = {}
        for name in names:
            for _ in range(3):
                link.request_param(name)  # type: ignore[attr-defined]
                if self.wait(lambda n=name: n in link.params, timeout_s / 3):  # type: ignore[attr-defined]
                    out[name] = link.params[name]  # type: ignore[attr-defined]
                    break
            else:
                if required:
                    raise LimitsRefused(f"the autopilot does not answer for parameter {name}")
                log.warning("the autopilot does not answer for parameter %s", name)
        return out

    def set(self, name: str, value: float, param_type: int, timeout_s: float = 6.0) -> float:
        """Set and read back; an integer parameter gets the next integer up (limits are only raised)."""
        link = self.link
        if param_type != REAL32:
            value = float(math.ceil(value - 1e-6))
        for _ in range(3):
            link.send_param(name, value, param_type)  # type: ignore[attr-defined]
            if self.wait(lambda: name in link.params, timeout_s / 3):  # type: ignore[attr-defined]
                got = link.params[name]  # type: ignore[attr-defined]
                if math.isclose(got, value, rel_tol=1e-4, abs_tol=1e-4):
                    return got
                raise LimitsRefused(f"the autopilot refused {name} = {value:g} (it kept {got:g})")
        raise LimitsRefused(f"the autopilot does not answer PARAM_SET {name}")


def prepare(
    link: object,
    mission: Mission,
    clock: Callable[[], float],
    sleep: Callable[[float], None],
    timeout_s: float = 30.0,
) -> Prepared:
    """Wait for the autopilot, read its limits and apply the mission's policy. Raises :class:`LimitsRefused`."""
    d = Driver(link, clock, sleep)
    url = link.url  # type: ignore[attr-defined]
    start = clock()
    while not d.wait(lambda: link.profile is not None and link.connected(clock()), 5.0):  # type: ignore[attr-defined]
        waited = clock() - start
        if waited >= timeout_s:
            raise NoAutopilot(f"no autopilot HEARTBEAT on {url} within {timeout_s:.0f} s")
        log.warning("waiting for the autopilot's heartbeat on %s (%.0f s)", url, waited)
    profile: AutopilotProfile = link.profile  # type: ignore[attr-defined]
    link_loss = mission.autopilot.link_loss
    names = [p.name for p in profile.limit_params] + [r.name for r in profile.required_params(link_loss)]
    raw = d.read(names)
    types = dict(link.param_types)  # type: ignore[attr-defined]
    policy = mission.autopilot.limits
    short = assess(profile, raw, mission.uav)
    wrong = wrong_required(profile, raw, link_loss)
    notes = [f"{profile.kind.value}: {', '.join(f'{n}={v:g}' for n, v in raw.items())}"]
    restore: dict[str, tuple[float, int]] = {}
    if policy is LimitPolicy.REFUSE and (short or wrong):
        if short:
            raise LimitsRefused(f"{short[0].line()} (autopilot.limits = refuse)")
        r = wrong[0]
        raise LimitsRefused(f"{r.name} = {raw[r.name]:g}, needs {r.value:g}: {r.why} (autopilot.limits = refuse)")
    if policy is LimitPolicy.SET:
        by_name = {p.name: p for p in profile.limit_params}
        for s in short:
            value = target_raw(by_name[s.name], mission.uav)
            d.set(s.name, value, types[s.name])
            restore[s.name] = (raw[s.name], types[s.name])
            notes.append(f"set {s.name} {raw[s.name]:g} → {value:g} for the mission")
    if wrong:
        for r in wrong:
            d.set(r.name, r.value, types[r.name])
            restore[r.name] = (raw[r.name], types[r.name])
            notes.append(f"set {r.name} {raw[r.name]:g} → {r.value:g}: {r.why}")
    if policy is LimitPolicy.CLAMP and short:
        uav = clamped_uav(profile, raw, mission.uav)
        notes.append(
            f"planning within the autopilot's limits: {uav.max_speed_m_s:g} m/s, {uav.max_accel_m_s2:.3g} m/s² "
            f"({'; '.join(s.line() for s in short)})"
        )
        mission = replace(mission, uav=uav)
    for n in notes:
        log.info("%s", n)
    return Prepared(mission, restore, notes)


def restore(link: object, prepared: Prepared, clock: Callable[[], float], sleep: Callable[[float], None]) -> list[str]:
    """Put back the parameters :func:`prepare` changed; returns those that could not be restored."""
    d = Driver(link, clock, sleep)
    failed = []
    for name, (value, param_type) in prepared.restore.items():
        try:
            d.set(name, value, param_type)
            log.info("restored %s = %g", name, value)
        except LimitsRefused as exc:
            log.warning("could not restore %s: %s", name, exc)
            failed.append(name)
    return failed
