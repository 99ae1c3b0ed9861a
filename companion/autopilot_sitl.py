"""Launchers for the real autopilots' SITL builds (PX4 v1.16 SIH, ArduCopter 4.5.7) used by ``corridor sitl``.

Each launcher starts the autopilot in its own scratch directory with its home at
the mission's start point (on the ground below ``uav.start_m``), and says where
the companion and the world connect:

- PX4 instance N (``px4 -i N``): the companion listens on the offboard link
  (PX4 sends from 14580+N to 14540+N); the world talks to the ground-station
  link at 18570+N (PX4 answers the address that last wrote to it).
- ArduCopter instance N (``-I N``): the companion on SERIAL0 (tcp 5760+10N, the
  simulation waits for it), the world on SERIAL1 (tcp 5762+10N).

The binaries are looked for in ``$CORRIDOR_AUTOPILOTS`` or ``../shared/autopilots``
beside the project. :class:`SitlUnavailable` says what is missing.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from companion.flight.autopilots import AutopilotKind
from companion.model import frames
from companion.model.mission import Mission

PX4_DIR, ARDUPILOT_DIR = "px4-1.16.0-sih", "ardupilot-copter-4.5.7"
#: SIH's airframe: linear drag (N per m/s) low enough that the 1 kg quad can fly the paper's 25 m/s
#: at 45° tilt (the default 1.0 caps it near 10 m/s whatever the autopilot is told).
PX4_SIH_PARAMS = {"SIH_KDV": "0.2"}
#: ArduPilot SITL's quad balances its drag at 45° tilt at ``refSpd`` (15.08 m/s by default, which caps it near
#: 17 m/s); this airframe (a JSON frame model, ``--model quad:FILE.json``) balances at 35 m/s, so the paper's
#: 25 m/s needs about 27° of tilt for drag.
ARDUPILOT_FRAME = {"refSpd": 35.0, "refAngle": 45.0}


class SitlUnavailable(RuntimeError):
    """The autopilot's SITL binary is not on this machine."""


def autopilots_dir() -> Path:
    env = os.environ.get("CORRIDOR_AUTOPILOTS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[1].parent / "shared" / "autopilots"


def available(kind: AutopilotKind) -> bool:
    base = autopilots_dir()
    return (
        (base / PX4_DIR / "bin" / "px4").exists()
        if kind is AutopilotKind.PX4
        else (base / ARDUPILOT_DIR / "arducopter").exists()
    )


def home_geodetic(mission: Mission) -> tuple[float, float, float]:
    """The autopilot's home: the ground (z = 0) below the mission's start point."""
    x, y, _ = mission.uav.start_m
    return frames.enu_to_geodetic(mission.origin, (x, y, 0.0))


@dataclass
class AutopilotProcess:
    """A running autopilot SITL and the URLs its clients use."""

    kind: AutopilotKind
    proc: subprocess.Popen
    companion_url: str
    world_url: str
    workdir: Path
    log_path: Path
    extra: dict[str, str] = field(default_factory=dict)

    def stop(self, timeout_s: float = 15.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)


def start_px4(
    mission: Mission, workdir: Path, instance: int = 0, params: dict[str, str] | None = None
) -> AutopilotProcess:
    """Start PX4 SIH instance ``instance``; ``params`` are set at boot (PX4_PARAM_<NAME>)."""
    workdir = workdir.resolve()  # PX4 runs in it: a relative path would not survive the chdir
    src = autopilots_dir() / PX4_DIR
    if not (src / "bin" / "px4").exists():
        raise SitlUnavailable(f"PX4 SITL not found in {src} (set CORRIDOR_AUTOPILOTS)")
    if not 0 <= instance <= 9:
        raise SitlUnavailable(f"PX4 instance {instance}: instances 0–9 have distinct ports")
    workdir.mkdir(parents=True, exist_ok=True)
    bindir = workdir / "bin"
    bindir.mkdir(exist_ok=True)
    shutil.copy(src / "bin" / "px4", bindir / "px4")
    (bindir / "px4").chmod(0o755)
    shutil.copy(src / "bin" / "px4-alias.sh", bindir / "px4-alias.sh")
    for line in (src / "bin" / "px4-alias.sh").read_text().splitlines():
        if line.startswith("alias ") and "=" in line:
            name = line[6:].split("=", 1)[0]
            link = bindir / f"px4-{name}"
            if not link.exists():
                link.symlink_to("px4")
    lat, lon, alt = home_geodetic(mission)
    env = dict(os.environ)
    env.update(
        PX4_SYS_AUTOSTART="10040",
        PX4_SIM_MODEL="sihsim_quadx",
        PX4_HOME_LAT=f"{lat:.8f}",
        PX4_HOME_LON=f"{lon:.8f}",
        PX4_HOME_ALT=f"{alt:.3f}",
    )
    for name, value in {**PX4_SIH_PARAMS, **(params or {})}.items():
        env[f"PX4_PARAM_{name}"] = value
    log_path = workdir / "px4.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [str(bindir / "px4"), "-i", str(instance), "-d", str(src / "etc")],
            cwd=workdir,
            env=env,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    return AutopilotProcess(
        AutopilotKind.PX4,
        proc,
        companion_url=f"udpin:127.0.0.1:{14540 + instance}",
        world_url=f"udpout:127.0.0.1:{18570 + instance}",
        workdir=workdir,
        log_path=log_path,
    )


def start_ardupilot(
    mission: Mission, workdir: Path, instance: int = 0, params: dict[str, float] | None = None
) -> AutopilotProcess:
    """Start ArduCopter SITL instance ``instance`` (a fresh EEPROM); ``params`` go into an extra defaults file."""
    workdir = workdir.resolve()
    src = autopilots_dir() / ARDUPILOT_DIR
    if not (src / "arducopter").exists():
        raise SitlUnavailable(f"ArduCopter SITL not found in {src} (set CORRIDOR_AUTOPILOTS)")
    workdir.mkdir(parents=True, exist_ok=True)
    defaults = [str(src / "copter.parm")]
    if params:
        extra = workdir / "extra.parm"
        extra.write_text("".join(f"{k} {v}\n" for k, v in params.items()))
        defaults.append(str(extra))
    frame = workdir / "frame.json"
    frame.write_text(json.dumps(ARDUPILOT_FRAME))
    lat, lon, alt = home_geodetic(mission)
    log_path = workdir / "arducopter.log"
    with log_path.open("w") as log:
        proc = subprocess.Popen(
            [
                str(src / "arducopter"),
                "--model",
                f"quad:{frame.name}",  # relative to cwd: AP_Filesystem does not stat absolute paths here
                "--speedup",
                "1",
                "--wipe",
                "--defaults",
                ",".join(defaults),
                "-I",
                str(instance),
                "--home",
                f"{lat:.8f},{lon:.8f},{alt:.3f},0",
            ],
            cwd=workdir,
            stdin=subprocess.DEVNULL,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    base = 5760 + 10 * instance
    return AutopilotProcess(
        AutopilotKind.ARDUPILOT,
        proc,
        companion_url=f"tcp:127.0.0.1:{base}",
        world_url=f"tcp:127.0.0.1:{base + 2}",
        workdir=workdir,
        log_path=log_path,
    )


def start(
    kind: AutopilotKind, mission: Mission, workdir: Path, instance: int = 0, params: dict | None = None
) -> AutopilotProcess:
    if kind is AutopilotKind.PX4:
        return start_px4(mission, workdir, instance, params)
    return start_ardupilot(mission, workdir, instance, params)
