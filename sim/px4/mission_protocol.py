"""The MAVLink mission protocol, as PX4 serves it: upload, download, clear, set current; missions and fences.

Upload: MISSION_COUNT → the autopilot requests each item with MISSION_REQUEST_INT
→ MISSION_ITEM_INT → … → MISSION_ACK. Download: MISSION_REQUEST_LIST →
MISSION_COUNT → the client requests items → MISSION_ITEM_INT. A mission upload
replaces the autopilot's mission, a fence upload its geofence
(:class:`sim.px4.auto.Geofence`); rally points are stored and listed back. Item
reports: MISSION_CURRENT (streamed) and MISSION_ITEM_REACHED.
"""

from __future__ import annotations

import logging
from typing import Any

from sim.px4.auto import FENCE, MISSION, RALLY, TRANSFER_TIMEOUT_S, Geofence, MissionItem, Transfer
from sim.px4.autopilot import Autopilot

log = logging.getLogger(__name__)

ACCEPTED, ERROR, INVALID_SEQUENCE, NO_SPACE, UNSUPPORTED = 0, 1, 13, 4, 3
MAX_ITEMS = 500


class MissionProtocol:
    """Handles MISSION_* messages for one autopilot; ``send(link, msg)`` answers the sender."""

    def __init__(self, autopilot: Autopilot, mav: Any, system_id: int, component_id: int) -> None:
        self.ap, self._mav = autopilot, mav
        self.system_id, self.component_id = system_id, component_id
        self.stored: dict[int, list[MissionItem]] = {MISSION: [], FENCE: [], RALLY: []}
        self.transfer: Transfer | None = None
        self._transfer_link: Any = None

    def _for_us(self, msg: Any) -> bool:
        return msg.target_system in (0, self.system_id) and msg.target_component in (0, self.component_id)

    def _ack(self, link: Any, msg: Any, result: int, mission_type: int) -> None:
        link.send(self._mav.mission_ack_encode(msg.get_srcSystem(), msg.get_srcComponent(), result, mission_type))

    def handle(self, link: Any, msg: Any, now_s: float) -> bool:
        """Act on a MISSION_* message; False if ``msg`` is not one."""
        kind = msg.get_type()
        if not kind.startswith("MISSION_") or not self._for_us(msg):
            return kind.startswith("MISSION_")
        mtype = int(getattr(msg, "mission_type", MISSION))
        if kind == "MISSION_COUNT":
            if mtype not in self.stored:
                self._ack(link, msg, UNSUPPORTED, mtype)
            elif msg.count > MAX_ITEMS:
                self._ack(link, msg, NO_SPACE, mtype)
            elif msg.count == 0:
                self._store(mtype, [])
                self._ack(link, msg, ACCEPTED, mtype)
            else:
                partner = (msg.get_srcSystem(), msg.get_srcComponent())
                self.transfer = Transfer(mtype, int(msg.count), partner, now_s + TRANSFER_TIMEOUT_S)
                self._transfer_link = link
                self._request(link, 0)
        elif kind in ("MISSION_ITEM_INT", "MISSION_ITEM"):
            self._item(link, msg, now_s)
        elif kind in ("MISSION_REQUEST_LIST",):
            items = self.stored.get(mtype)
            if items is None:
                self._ack(link, msg, UNSUPPORTED, mtype)
            else:
                link.send(
                    self._mav.mission_count_encode(msg.get_srcSystem(), msg.get_srcComponent(), len(items), mtype)
                )
        elif kind in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            items = self.stored.get(mtype, [])
            if 0 <= msg.seq < len(items):
                link.send(self._encode(items[msg.seq], msg.get_srcSystem(), msg.get_srcComponent()))
            else:
                self._ack(link, msg, INVALID_SEQUENCE, mtype)
        elif kind == "MISSION_CLEAR_ALL":
            types = list(self.stored) if mtype == 255 else [mtype]
            for t in types:
                self._store(t, [])
            self._ack(link, msg, ACCEPTED, mtype)
        elif kind == "MISSION_SET_CURRENT":
            if 0 <= msg.seq < len(self.ap.mission_items):
                self.ap.mission_current = int(msg.seq)
                link.send(self.current())
        return True

    def _request(self, link: Any, seq: int) -> None:
        assert self.transfer is not None
        sysid, compid = self.transfer.partner
        link.send(self._mav.mission_request_int_encode(sysid, compid, seq, self.transfer.mission_type))

    def _item(self, link: Any, msg: Any, now_s: float) -> None:
        t = self.transfer
        if t is None or (msg.get_srcSystem(), msg.get_srcComponent()) != t.partner:
            return
        if msg.seq != t.next_seq:
            if msg.seq < t.next_seq:  # a repeat: ask again for the one we need
                self._request(link, t.next_seq)
            return
        is_int = msg.get_type() == "MISSION_ITEM_INT"
        x = int(msg.x) if is_int else round(msg.x * 1e7)
        y = int(msg.y) if is_int else round(msg.y * 1e7)
        t.items.append(
            MissionItem(
                int(msg.seq),
                int(msg.frame),
                int(msg.command),
                float(msg.param1),
                float(msg.param2),
                float(msg.param3),
                float(msg.param4),
                x,
                y,
                float(msg.z),
                int(msg.autocontinue),
                t.mission_type,
            )
        )
        t.deadline_s = now_s + TRANSFER_TIMEOUT_S
        if t.done:
            self._store(t.mission_type, t.items)
            self._ack(link, msg, ACCEPTED, t.mission_type)
            self.transfer = None
        else:
            self._request(link, t.next_seq)

    def _store(self, mission_type: int, items: list[MissionItem]) -> None:
        self.stored[mission_type] = list(items)
        if mission_type == MISSION:
            self.ap.set_mission(items)
        elif mission_type == FENCE:
            self.ap.fence = Geofence.from_items(items, self.ap.mission.origin)
            self.ap.fence_breached = False
        log.info("mission type %d: %d items stored", mission_type, len(items))

    def _encode(self, it: MissionItem, sysid: int, compid: int) -> Any:
        return self._mav.mission_item_int_encode(
            sysid,
            compid,
            it.seq,
            it.frame,
            it.command,
            int(it.seq == self.ap.mission_current),
            it.autocontinue,
            it.param1,
            it.param2,
            it.param3,
            it.param4,
            it.x,
            it.y,
            it.z,
            it.mission_type,
        )

    def expire(self, now_s: float) -> None:
        """Abandon an upload whose client went quiet (as PX4 does after its retries)."""
        if self.transfer is not None and now_s > self.transfer.deadline_s:
            log.warning("mission upload abandoned at item %d of %d", self.transfer.next_seq, self.transfer.count)
            self.transfer = None

    def current(self) -> Any:
        total = len(self.ap.mission_items)
        seq = min(self.ap.mission_current, max(total - 1, 0))
        return self._mav.mission_current_encode(seq, total, 0, 0)

    def reached(self) -> list[Any]:
        out = [self._mav.mission_item_reached_encode(seq) for seq in self.ap.reached]
        self.ap.reached.clear()
        return out
