"""Zenoh: key expressions, payload encoding and session configuration (DESIGN.md).

The embedded default is peer mode on loopback with multicast scouting off: the
companion (the hub on the UAV) listens on ``tcp/127.0.0.1:7447`` and every
other local process connects there (and keeps retrying until it answers).
``--zenoh FILE`` replaces all of it with the user's JSON5 config.
"""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Any

HUB_ENDPOINT = "tcp/127.0.0.1:7447"


#: How a peer retries its hub after a lost link: within a second, not Zenoh's default back-off to 4 s.
RECONNECT = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


class Role(Enum):
    HUB = "hub"  # listens (the companion)
    PEER = "peer"  # connects to the hub (simulator world, radio drivers, relays)


def node_report_key(fleet: str, node_id: str) -> str:
    return f"corridor/{fleet}/node/{node_id}/report"


def jammer_report_key(fleet: str, jammer_id: str) -> str:
    return f"corridor/{fleet}/jammer/{jammer_id}/report"


def radio_key(fleet: str, node_id: str) -> str:
    return f"corridor/{fleet}/radio/{node_id}"


def uav_key(fleet: str, uav_id: str, what: str) -> str:
    return f"corridor/{fleet}/uav/{uav_id}/{what}"


def encode(payload: dict[str, Any]) -> bytes:
    """UTF-8 JSON, NaN refused (the receiver would reject it anyway)."""
    return json.dumps(payload, allow_nan=False, separators=(",", ":")).encode("utf-8")


def config(role: Role, config_file: str | Path | None = None, endpoint: str = HUB_ENDPOINT) -> Any:
    """A ``zenoh.Config``: the user's file if given, else the loopback default for ``role``."""
    import zenoh

    if config_file is not None:
        return zenoh.Config.from_file(str(config_file))
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    if role is Role.HUB:
        cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    else:
        cfg.insert_json5("listen/endpoints", "[]")
        cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
        cfg.insert_json5("connect/timeout_ms", "-1")  # keep retrying until the hub answers
        cfg.insert_json5("connect/retry", json.dumps(RECONNECT))
    return cfg
