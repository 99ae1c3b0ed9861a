"""The setpoint stream's thread: it beats on while the loop's thread is busy, and outlives a failing beat."""

from __future__ import annotations

import threading
import time

import numpy as np

from companion.flight.stream import StreamThread


def busy(seconds: float) -> int:
    """Pure-Python work that holds the GIL but for the interpreter's switches (a burst of reports, say)."""
    end, n = time.perf_counter() + seconds, 0
    while time.perf_counter() < end:
        n += sum(range(1000))
    return n


def test_beats_go_on_while_the_caller_is_busy() -> None:
    beats: list[float] = []
    stream = StreamThread(beats.append, time.perf_counter, 1.0 / 30.0)
    stream.start()
    try:
        busy(1.5)
    finally:
        stream.stop()
    gaps = np.diff(beats)
    assert len(beats) >= 1.5 * 30  # at least the setpoint rate (it beats at 4×)
    assert gaps.max() < 0.15, gaps.max()
    assert stream.max_gap_s < 0.15 and stream.take_gap() < 0.15
    assert stream.take_gap() < 0.05  # taking resets it


def test_a_failing_beat_is_counted_and_the_stream_carries_on() -> None:
    calls: list[float] = []
    lock = threading.Lock()

    def beat(now_s: float) -> None:
        with lock:
            calls.append(now_s)
            if len(calls) <= 3:
                raise RuntimeError("a bug in one beat")

    stream = StreamThread(beat, time.perf_counter, 1.0 / 30.0)
    stream.start()
    time.sleep(0.5)
    stream.stop()
    assert stream.errors == 3
    assert len(calls) > 10  # it went on beating after the errors
