"""Files written whole: aside, then renamed into place (the one idiom for every file another reader may watch)."""

from __future__ import annotations

import os
from pathlib import Path


def write_whole(path: Path, text: str, mode: int = 0o644) -> None:
    """Write ``text`` (UTF-8) to ``path`` so that no reader ever sees it half written: to a file aside in the same
    directory (named for this process, created with permissions ``mode``), then renamed over ``path``. Raises
    ``OSError`` as the writes do; the caller decides what a failed write costs."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, mode)
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        f.write(text)
    os.replace(tmp, path)
