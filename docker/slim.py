"""Trim the image's virtual environment (run in the build stage, on /opt/corridor).

- the Rerun viewer binary (``rerun_cli/rerun``, ~300 MB): the flight only records; view the .rrd elsewhere;
- CasADi's C headers and static libraries (code generation and linking only) and its duplicated shared
  libraries: a wheel cannot hold symlinks, so ``libX.so``, ``libX.so.3`` and ``libX.so.3.7`` are three copies;
  the copies become symlinks to one;
- pymavlink's dialects other than the ones the flight loads (all: mavutil's default, common, ardupilotmega,
  minimal, standard).
"""

from __future__ import annotations

import hashlib
import shutil
import sys
from pathlib import Path

KEEP_DIALECTS = {"__init__", "all", "common", "ardupilotmega", "minimal", "standard"}


def main(venv: Path) -> None:
    (site,) = (venv / "lib").glob("python3*/site-packages")
    before = _size(venv)
    (site / "rerun_cli" / "rerun").unlink(missing_ok=True)
    casadi = site / "casadi"
    shutil.rmtree(casadi / "include", ignore_errors=True)
    for lib in casadi.glob("*.a"):
        lib.unlink()
    _dedupe(casadi)
    for version in ("v10", "v20"):
        for f in (site / "pymavlink" / "dialects" / version).iterdir():
            if f.is_file() and f.name.split(".")[0] not in KEEP_DIALECTS:
                f.unlink()
    print(f"slim: {before / 1e6:.0f} MB -> {_size(venv) / 1e6:.0f} MB")


def _dedupe(folder: Path) -> None:
    """Identical regular files in ``folder`` become relative symlinks to the one with the shortest name."""
    groups: dict[tuple[int, str], list[Path]] = {}
    for f in folder.iterdir():
        if f.is_file() and not f.is_symlink() and ".so" in f.name:
            digest = hashlib.sha256(f.read_bytes()).hexdigest()
            groups.setdefault((f.stat().st_size, digest), []).append(f)
    for files in groups.values():
        keep, *copies = sorted(files, key=lambda p: (len(p.name), p.name))
        for copy in copies:
            copy.unlink()
            copy.symlink_to(keep.name)


def _size(folder: Path) -> int:
    return sum(f.stat().st_size for f in folder.rglob("*") if f.is_file() and not f.is_symlink())


if __name__ == "__main__":
    main(Path(sys.argv[1]))
