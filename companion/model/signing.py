"""MAVLink 2 message signing: the key file, the persisted timestamp and a connection's set-up.

The key is 32 bytes, in a file readable by its owner only (mode 0600 or
stricter), either raw or as 64 hex digits. The signing timestamp (10 µs units
since 2015-01-01, MAVLink's) must never go back, across restarts too: it is
kept beside the key in ``KEY.timestamp`` and each start takes the later of it
and the clock. :func:`setup` signs every outgoing message of a pymavlink
connection and rejects every unsigned or wrongly signed incoming one, except the
message ids in ``allow_unsigned`` (the autopilot's side accepts HEARTBEAT and
RADIO_STATUS unsigned, as PX4 and ArduPilot do).
"""

from __future__ import annotations

import logging
import os
import stat
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from companion.model.files import write_whole

log = logging.getLogger(__name__)

KEY_BYTES = 32
EPOCH_2015_S = 1_420_070_400
TICKS_PER_S = 100_000  # MAVLink's signing timestamp counts 10 µs
#: HEARTBEAT and RADIO_STATUS: what an autopilot accepts unsigned with signing on.
AUTOPILOT_UNSIGNED_IDS = frozenset({0, 109})


class SigningError(ValueError):
    """A signing key that cannot be used (the message names the file)."""


@dataclass(frozen=True)
class SigningKey:
    """A MAVLink 2 signing key and where its timestamp is kept."""

    secret: bytes
    path: Path

    def __post_init__(self) -> None:
        if len(self.secret) != KEY_BYTES:
            raise SigningError(f"{self.path}: a signing key is {KEY_BYTES} bytes, not {len(self.secret)}")

    @property
    def timestamp_path(self) -> Path:
        return self.path.with_name(self.path.name + ".timestamp")

    @classmethod
    def load(cls, path: str | Path) -> SigningKey:
        """Read and check a key file: 32 raw bytes or 64 hex digits, owner-only permissions."""
        p = Path(path)
        try:
            mode = p.stat().st_mode
            raw = p.read_bytes()
        except OSError as exc:
            raise SigningError(f"{p}: cannot read the signing key ({exc.strerror})") from None
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SigningError(f"{p}: the signing key is readable by others (mode {stat.S_IMODE(mode):o}; chmod 600)")
        text = raw.strip()
        if len(text) == 2 * KEY_BYTES:
            try:
                return cls(bytes.fromhex(text.decode("ascii")), p)
            except (UnicodeDecodeError, ValueError):
                pass
        return cls(raw, p)


def write_key(path: str | Path, secret: bytes) -> SigningKey:
    """Write ``secret`` as a hex key file created owner-only (for tools and tests)."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(secret.hex() + "\n")
    return SigningKey(secret, p)


def clock_ticks(now_s: float) -> int:
    """MAVLink's signing timestamp for a UNIX time."""
    return int(max(now_s - EPOCH_2015_S, 0.0) * TICKS_PER_S)


def initial_timestamp(key: SigningKey, now_s: float) -> int:
    """The later of the clock and the persisted timestamp (plus one): never back, even with the clock set back."""
    try:
        persisted = int(key.timestamp_path.read_text().strip())
    except (OSError, ValueError):
        persisted = 0
    return max(clock_ticks(now_s), persisted + 1)


def persist_timestamp(key: SigningKey, conn: Any) -> None:
    """Keep the connection's current signing timestamp beside the key (atomic replace)."""
    ts = int(conn.mav.signing.timestamp)
    try:
        write_whole(key.timestamp_path, f"{ts}\n", 0o600)
    except OSError as exc:
        log.warning("cannot persist the signing timestamp to %s: %s", key.timestamp_path, exc)


def setup(
    conn: Any, key: SigningKey, now_s: float, allow_unsigned: frozenset[int] = frozenset(), link_id: int = 0
) -> None:
    """Sign everything ``conn`` sends; accept only signed messages, and unsigned ones of ``allow_unsigned``."""

    def unsigned_ok(_mav: Any, msg_id: int) -> bool:
        return msg_id in allow_unsigned

    conn.setup_signing(
        key.secret,
        sign_outgoing=True,
        allow_unsigned_callback=unsigned_ok,
        initial_timestamp=initial_timestamp(key, now_s),
        link_id=link_id,
    )
    persist_timestamp(key, conn)
