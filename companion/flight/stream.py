"""The setpoint stream's own thread, for the companion on the wall clock.

An autopilot in its external mode wants setpoints at a steady rate (PX4 leaves
Offboard after ``COM_OF_LOSS_T`` without one). The flight loop's tick does
everything else too: it reads the MAVLink backlog, feeds a burst of reports to
the trackers, adopts plans and records them. On a loaded companion any of those
can take longer than a setpoint period, so in flight the stream does not wait
for the tick: :class:`StreamThread` calls the loop's ``beat`` every quarter of
a setpoint period, and the loop sends a setpoint when one is due (its own rate
limit). The evaluator has no thread: it drives the same loop's tick, which then
streams inline.

The thread also watches its own gaps: a gap longer than a few periods means the
whole process stopped (frozen, swapped out, its host overloaded), which the
loop treats as a stall; a long tick alone is not one while the stream flows.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger(__name__)

#: How many beat errors are logged with their traceback (the rest are counted).
LOGGED_ERRORS = 5


class StreamThread:
    """Calls ``beat(now_s)`` every ``period_s / 4`` on ``clock`` until :meth:`stop`; started by :meth:`start`."""

    def __init__(self, beat: Callable[[float], None], clock: Callable[[], float], period_s: float) -> None:
        if not period_s > 0.0:
            raise ValueError(f"stream period must be positive, got {period_s}")
        self.beat, self.clock, self.period_s = beat, clock, period_s
        self.errors = 0
        self.max_gap_s = 0.0  # the longest time between two beats, whole flight
        self._gap_s = 0.0  # the longest since the last take_gap()
        self._gap_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="setpoints", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def take_gap(self) -> float:
        """The longest gap between beats since the last call, s (and reset it)."""
        with self._gap_lock:
            gap, self._gap_s = self._gap_s, 0.0
        return gap

    def _run(self) -> None:
        last = self.clock()
        wait_s = self.period_s / 4.0
        while not self._stop.is_set():
            now = self.clock()
            gap = now - last
            last = now
            with self._gap_lock:
                self._gap_s = max(self._gap_s, gap)
            self.max_gap_s = max(self.max_gap_s, gap)
            try:
                self.beat(now)
            except Exception:  # the stream must outlive any bug in one beat; each is counted, the first logged
                self.errors += 1
                if self.errors <= LOGGED_ERRORS:
                    log.exception("setpoint beat failed (%d so far)", self.errors)
            self._stop.wait(wait_s)
