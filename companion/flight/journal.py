"""The companion's flight journal: what a restarted companion needs to carry on.

``DIR/journal.jsonl`` is append-only JSON lines, each written in one call,
flushed and fsynced before the next, so a SIGKILL at any instant leaves every
earlier line intact and at most the last one torn; :func:`read` skips a torn
line (and any line that does not parse), and :meth:`Journal.open` starts a
fresh line after one. Records (``kind``):

- ``prepared``: the autopilot parameters the companion changed, with the
  values to restore after landing (a restarted companion restores these, not
  the values it finds);
- ``progress``: the mission's start (wall clock, s), the bits received from
  each node so far, the phase (at most every ``period_s``, and whenever the
  bits or the start change);
- ``end``: the exit reason; a journal that ends with one is not resumed.
"""

from __future__ import annotations

import json
import logging
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

FILE_NAME = "journal.jsonl"
BEAT_S = 5.0  # a progress record at least this often, changed or not


class JournalError(RuntimeError):
    """A journal that cannot be resumed (the message says why and names the file)."""


@dataclass
class JournalState:
    """What the journal says, its last record of each kind winning."""

    mission: str | None = None
    mission_start_wall_s: float | None = None
    bits_received: dict[str, float] = field(default_factory=dict)
    restore: dict[str, tuple[float, int]] = field(default_factory=dict)
    ended: str | None = None
    records: int = 0
    skipped: int = 0  # torn or unreadable lines


class Journal:
    """The writer. Opened by :meth:`open`, never in the constructor."""

    def __init__(self, path: Path, period_s: float = 0.5) -> None:
        self.path = path
        self.period_s = period_s
        self._fh: Any = None
        self._last_progress: tuple[float | None, dict[str, float]] | None = None
        self._next_change_s = self._next_beat_s = -math.inf
        self.written = 0

    def open(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        torn = self.path.exists() and self.path.stat().st_size > 0 and not self.path.read_bytes().endswith(b"\n")
        self._fh = self.path.open("a", encoding="utf-8")
        if torn:
            self._fh.write("\n")  # the killed writer's partial line ends here; read() skips it

    def _write(self, record: dict[str, Any]) -> None:
        if self._fh is None:
            return
        self._fh.write(json.dumps(record, separators=(",", ":")) + "\n")
        self._fh.flush()
        os.fsync(self._fh.fileno())
        self.written += 1

    def prepared(self, mission: str, restore: dict[str, tuple[float, int]]) -> None:
        self._write({"kind": "prepared", "mission": mission, "restore": {k: list(v) for k, v in restore.items()}})

    def progress(
        self, now_s: float, mission_start_wall_s: float | None, bits_received: dict[str, float], phase: str
    ) -> None:
        state = (mission_start_wall_s, dict(bits_received))
        changed = state != self._last_progress
        if not ((changed and now_s >= self._next_change_s) or now_s >= self._next_beat_s):
            return
        self._last_progress = state
        self._next_change_s, self._next_beat_s = now_s + self.period_s, now_s + BEAT_S
        self._write(
            {
                "kind": "progress",
                "wall_s": now_s,
                "mission_start_wall_s": mission_start_wall_s,
                "bits_received": bits_received,
                "phase": phase,
            }
        )

    def end(self, exit_reason: str) -> None:
        self._write({"kind": "end", "exit": exit_reason})

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None


def read(path: Path) -> JournalState:
    """The journal's state; raises :class:`JournalError` if there is none to read."""
    if not path.exists():
        raise JournalError(f"{path}: no journal to resume from")
    state = JournalState()
    for line in path.read_bytes().split(b"\n"):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            kind = rec["kind"]
            if kind == "prepared":
                state.mission = str(rec["mission"])
                state.restore = {str(k): (float(v[0]), int(v[1])) for k, v in rec["restore"].items()}
            elif kind == "progress":
                start = rec["mission_start_wall_s"]
                state.mission_start_wall_s = float(start) if start is not None else None
                bits = {str(k): float(v) for k, v in rec["bits_received"].items()}
                for node, b in bits.items():  # totals only grow: a record never takes data back
                    state.bits_received[node] = max(state.bits_received.get(node, 0.0), b)
            elif kind == "end":
                state.ended = str(rec["exit"])
            else:
                raise ValueError(f"unknown record kind {kind!r}")
            state.records += 1
        except (ValueError, KeyError, TypeError, IndexError, AttributeError) as exc:
            state.skipped += 1
            log.warning("%s: skipped an unreadable journal line (%s)", path, str(exc)[:60])
    return state
