"""The companion's output folder on a vehicle that flies again and again (a systemd service).

One folder, ``OUT``, holds the flight in progress (journal.jsonl, companion.rrd,
companion.json at the end). :func:`claim` decides, before a start, whether the
folder holds an unfinished flight (a crash or a power cut: resume it) or a
finished one (move it aside to ``OUT-YYYYmmdd-HHMMSS`` and start afresh), and
deletes the oldest moved-aside flights while the disk has less free space than
asked for, so recordings never fill it.
"""

from __future__ import annotations

import logging
import shutil
import time
from collections.abc import Callable
from pathlib import Path

from companion.flight import journal

log = logging.getLogger(__name__)


def claim(
    out: Path,
    mission_name: str,
    keep_free_bytes: int,
    now_s: float,
    free_bytes: Callable[[Path], int] | None = None,
) -> bool:
    """Prepare ``out`` for a start at UNIX time ``now_s``; True when the flight in it should be resumed.

    Resumed: a journal of this mission that has not ended and no companion.json (the process died in
    flight). Anything else already in ``out`` is moved aside, never deleted; then the oldest moved-aside
    flights are deleted while the free space is below ``keep_free_bytes`` (the one in ``out`` never is).
    """
    free = free_bytes or (lambda folder: shutil.disk_usage(folder).free)
    path = out / "journal.jsonl"
    if path.exists() and not (out / "companion.json").exists():
        try:
            state = journal.read(path)
        except journal.JournalError as exc:
            log.warning("%s; starting a new flight", exc)
        else:
            if state.ended is None and state.mission in (None, mission_name):
                log.info("%s: an unfinished flight of %s; resuming it", out, mission_name)
                return True
    if out.exists() and any(out.iterdir()):
        stamp = time.strftime("%Y%m%d-%H%M%S", time.gmtime(now_s))
        aside = out.with_name(f"{out.name}-{stamp}")
        n = 1
        while aside.exists():
            n += 1
            aside = out.with_name(f"{out.name}-{stamp}-{n}")
        out.rename(aside)
        log.info("the previous flight in %s moved to %s", out, aside)
    out.mkdir(parents=True, exist_ok=True)
    for old in sorted(p for p in out.parent.glob(f"{out.name}-*") if p.is_dir()):
        have = free(out.parent)
        if have >= keep_free_bytes:
            break
        log.warning("%.0f MB free: deleting the oldest flight %s", have / 1e6, old)
        shutil.rmtree(old)
    return False
