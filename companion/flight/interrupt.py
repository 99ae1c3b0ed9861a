"""Long computations in the main thread that Ctrl-C and SIGTERM can still stop.

CasADi checks for signals during its solves and builds, in the main thread only, and takes
one as a reason to stop that solve: the solve fails (IPOPT: ``NonIpopt_Exception_Thrown``,
with a ``KeyboardInterruptException`` warning) and the ``KeyboardInterrupt`` is lost. A
one-process ``corridor eval`` of a five-node mission flew on for minutes after a SIGTERM
(each signal cost one solve). Run in a worker thread, the computation is not checked, and
the main thread, which only waits for it, receives the interrupt at once.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import TypeVar

T = TypeVar("T")

#: How often the waiting main thread wakes (s); a signal interrupts the wait anyway.
POLL_S = 0.2
#: The computations not finished yet, each by the Event it sets when done (a flag of their own, not the
#: thread's: a ``Thread.join`` interrupted by the signal leaves the thread marked as stopped while it still
#: runs, CPython 3.11).
_running: set[threading.Event] = set()


def abandoned() -> bool:
    """Whether a computation whose caller was interrupted is still running (the process must then end without
    the interpreter's exit, which would pull its libraries from under it)."""
    return bool(_running)


def interruptible(fn: Callable[[], T], name: str = "interruptible") -> T:
    """``fn()`` run in a daemon thread while the calling thread waits; its result, or its exception re-raised.

    A ``KeyboardInterrupt`` in the waiting thread abandons the computation: the daemon thread is left to end
    with the process (see :func:`abandoned`). Call it from the main thread only (elsewhere there is no signal to
    wait for).
    """
    box: list[tuple[bool, object]] = []
    done = threading.Event()

    def target() -> None:
        try:
            box.append((True, fn()))
        except BaseException as exc:  # handed to the waiting thread, which raises it
            box.append((False, exc))
        finally:
            _running.discard(done)
            done.set()

    _running.add(done)
    threading.Thread(target=target, name=name, daemon=True).start()
    while not done.wait(POLL_S):
        pass
    ok, value = box[0]
    if not ok:
        assert isinstance(value, BaseException)
        raise value
    return value  # type: ignore[return-value]
