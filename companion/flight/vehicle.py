"""What the flight loop talks to: the autopilot (:class:`Vehicle`: the MAVLink link, or the evaluator's in-process
autopilot) and where it reports (:class:`Sink`: the Rerun recorder and the Zenoh status publisher)."""

from __future__ import annotations

from typing import Any, Protocol

import numpy as np

from companion.flight.link import Telemetry


class Vehicle(Protocol):
    """What the loop needs of the autopilot: the MAVLink link or an in-process one."""

    url: str
    telemetry: Telemetry
    acks: dict[int, int]

    def poll(self, now_s: float) -> None: ...

    def connected(self, now_s: float, timeout_s: float = 3.0) -> bool: ...

    def heartbeat(self) -> None: ...

    def arm(self) -> None: ...

    def takeoff(self, altitude_m: float) -> None: ...

    def offboard(self) -> None: ...

    def hold(self) -> None: ...

    def land(self) -> None: ...

    def setpoint(
        self, position_m: np.ndarray, velocity_m_s: np.ndarray, acceleration_m_s2: np.ndarray, time_boot_ms: int = 0
    ) -> None: ...


class Sink(Protocol):
    """Where the loop reports: the Rerun recorder and the Zenoh status publisher."""

    def __call__(self, what: str, **values: Any) -> None: ...
