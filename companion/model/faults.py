"""Fault specifications for flown fault injection (``corridor sitl --fault KIND@START[:DURATION]``).

A fault is named by its kind and placed in mission time (seconds since the
first plan started): ``mavlink-outage@20s:5s``, ``planner-error@10s``. Each kind
has a default duration (or count) where the text gives none. This module only
parses and validates; the faults are made by the runner's relays and process
control (:mod:`companion.fault_injection`), the companion's planner wrapper
(:mod:`companion.planning.faulty`) and the simulator's sensing.
"""

from __future__ import annotations

import enum
import re
from dataclasses import dataclass


class FaultKind(enum.Enum):
    MAVLINK_OUTAGE = "mavlink-outage"  # the companion–autopilot link drops everything, both ways
    ZENOH_OUTAGE = "zenoh-outage"  # the sensing/radio link to the companion is down
    PLANNER_ERROR = "planner-error"  # the next ERROR_SOLVES solves raise
    PLANNER_STALL = "planner-stall"  # a solve hangs for the duration
    COMPANION_KILL = "companion-kill"  # SIGKILL; the runner restarts it RESTART_DELAY_S later
    REPORT_NOISE = "report-noise"  # node and jammer reports off by NOISE_M for the duration


#: Solves that raise after a planner-error fault.
ERROR_SOLVES = 3
#: Seconds between the kill of the companion and its restart.
RESTART_DELAY_S = 2.0
#: Horizontal error of every report in a report-noise burst, in metres.
NOISE_M = 40.0

_DEFAULT_DURATION_S = {
    FaultKind.MAVLINK_OUTAGE: 5.0,
    FaultKind.ZENOH_OUTAGE: 10.0,
    FaultKind.PLANNER_ERROR: 0.0,
    FaultKind.PLANNER_STALL: 2.0,
    FaultKind.COMPANION_KILL: RESTART_DELAY_S,
    FaultKind.REPORT_NOISE: 5.0,
}

_SECONDS = r"(\d+(?:\.\d+)?)s?"
_PATTERN = re.compile(rf"^(?P<kind>[a-z-]+)@{_SECONDS}(?::{_SECONDS})?$")


class FaultSpecError(ValueError):
    """A fault specification that cannot be parsed (the message names it)."""


@dataclass(frozen=True)
class FaultSpec:
    """One fault: ``kind`` starting at ``start_s`` of mission time, lasting ``duration_s``."""

    kind: FaultKind
    start_s: float
    duration_s: float

    def __post_init__(self) -> None:
        if not (self.start_s >= 0.0 and self.duration_s >= 0.0):
            raise FaultSpecError(f"{self.kind.value}: start and duration must be non-negative")

    @property
    def end_s(self) -> float:
        return self.start_s + self.duration_s

    @property
    def text(self) -> str:
        return f"{self.kind.value}@{self.start_s:g}s" + (f":{self.duration_s:g}s" if self.duration_s else "")

    @classmethod
    def parse(cls, text: str) -> FaultSpec:
        """``KIND@START[:DURATION]``, times in seconds with an optional ``s``."""
        m = _PATTERN.match(text.strip())
        if m is None:
            raise FaultSpecError(f"fault {text!r}: expected KIND@START[:DURATION], e.g. mavlink-outage@20s:5s")
        try:
            kind = FaultKind(m["kind"])
        except ValueError:
            kinds = ", ".join(k.value for k in FaultKind)
            raise FaultSpecError(f"fault {text!r}: unknown kind {m['kind']!r} (expected one of {kinds})") from None
        start = float(m.group(2))
        duration = float(m.group(3)) if m.group(3) is not None else _DEFAULT_DURATION_S[kind]
        return cls(kind, start, duration)

    def to_json(self) -> dict:
        return {"kind": self.kind.value, "start_s": self.start_s, "duration_s": self.duration_s, "spec": self.text}
