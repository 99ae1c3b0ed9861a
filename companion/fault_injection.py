"""The runner's side of fault injection: lossy relays between the processes.

A fault on a link is made where it happens in reality, between the processes,
never by a flag inside the component under test:

- :class:`UdpRelay` sits between an autopilot that sends UDP to a fixed port
  and the companion's ``udpin`` port; :class:`TcpRelay` between a TCP client
  (the companion on ArduPilot's port, the simulator's Zenoh session) and its
  server. While a relay is :meth:`~Relay.down`, it forwards nothing, both ways:
  UDP datagrams and TCP bytes are dropped (a MAVLink parser resynchronises on
  the next frame); with ``cut_connections`` a TCP relay closes its connections
  instead and refuses new ones until it is up (a Zenoh session then sees its
  link close, as on a radio that loses its carrier, and reconnects).

Relays run in daemon threads and log every outage; counters say what they dropped.
"""

from __future__ import annotations

import logging
import selectors
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

from companion.model.faults import FaultKind, FaultSpec

log = logging.getLogger(__name__)


@dataclass
class RelayCounters:
    forwarded: int = 0
    dropped: int = 0
    cut: int = 0  # connections closed by an outage
    outages: list[tuple[float, float]] = field(default_factory=list)


class Relay:
    """Common outage control of the relays."""

    name = "relay"

    def __init__(self) -> None:
        self._down = threading.Event()
        self._stop = threading.Event()
        self.counters = RelayCounters()
        self._thread: threading.Thread | None = None

    def down(self) -> None:
        log.warning("%s: outage starts", self.name)
        self._down.set()
        self._on_down()

    def up(self) -> None:
        log.warning("%s: outage ends", self.name)
        self._down.clear()

    @property
    def is_down(self) -> bool:
        return self._down.is_set()

    def _on_down(self) -> None:
        pass

    def start(self) -> None:
        self._thread = threading.Thread(target=self._guarded, name=self.name, daemon=True)
        self._thread.start()

    def _guarded(self) -> None:
        try:
            self._run()
        except Exception:  # a relay that dies would look like a permanent outage: say so
            log.exception("%s died", self.name)

    def _run(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        else:
            self._close_sockets()  # never started: its sockets are still the constructor's

    def _close_sockets(self) -> None:
        pass


class UdpRelay(Relay):
    """Datagrams to ``listen_port`` go to ``forward_port``; replies go back to their last sender."""

    def __init__(self, listen_port: int, forward_port: int, name: str = "mavlink relay") -> None:
        super().__init__()
        self.name = name
        self.outer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.outer.bind(("127.0.0.1", listen_port))
        self.inner = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.inner.bind(("127.0.0.1", 0))
        self.forward = ("127.0.0.1", forward_port)
        self._peer: tuple[str, int] | None = None

    def _close_sockets(self) -> None:
        self.outer.close()
        self.inner.close()

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.outer, selectors.EVENT_READ, "out")
        sel.register(self.inner, selectors.EVENT_READ, "in")
        try:
            while not self._stop.is_set():
                for key, _ in sel.select(0.2):
                    sock: socket.socket = key.fileobj  # type: ignore[assignment]
                    try:
                        data, addr = sock.recvfrom(65535)
                    except OSError:
                        continue
                    if key.data == "out":
                        self._peer = addr
                        target: tuple[str, int] | None = self.forward
                        sender = self.inner
                    else:
                        target, sender = self._peer, self.outer
                    if self.is_down or target is None:
                        self.counters.dropped += 1
                        continue
                    try:
                        sender.sendto(data, target)
                        self.counters.forwarded += 1
                    except OSError:
                        self.counters.dropped += 1
        finally:
            sel.close()
            self.outer.close()
            self.inner.close()


class TcpRelay(Relay):
    """Connections to ``listen_port`` are piped to ``forward_port``."""

    def __init__(
        self, listen_port: int, forward_port: int, name: str = "tcp relay", cut_connections: bool = False
    ) -> None:
        super().__init__()
        self.name = name
        self.cut_connections = cut_connections
        self.server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self.server.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self.server.bind(("127.0.0.1", listen_port))
        self.server.listen(8)
        self.forward_port = forward_port
        self._pairs: dict[socket.socket, socket.socket] = {}
        self._lock = threading.Lock()

    def _close_sockets(self) -> None:
        self.server.close()

    def _on_down(self) -> None:
        if self.cut_connections:
            with self._lock:
                socks = list(self._pairs)
                self._pairs.clear()
            for s in socks:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            self.counters.cut += len(socks) // 2

    def _run(self) -> None:
        sel = selectors.DefaultSelector()
        sel.register(self.server, selectors.EVENT_READ, None)
        registered: set[socket.socket] = set()
        try:
            while not self._stop.is_set():
                with self._lock:
                    live = set(self._pairs)
                for s in registered - live:  # cut or closed
                    sel.unregister(s)
                    s.close()
                for s in live - registered:
                    sel.register(s, selectors.EVENT_READ, None)
                registered = live
                for key, _ in sel.select(0.1):
                    if key.fileobj is self.server:
                        self._accept()
                        continue
                    self._pump(key.fileobj)  # type: ignore[arg-type]
        finally:
            sel.close()
            for s in registered:
                s.close()
            self.server.close()

    def _accept(self) -> None:
        client, _ = self.server.accept()
        if self.is_down and self.cut_connections:
            client.close()  # no carrier: refused
            return
        try:
            upstream = socket.create_connection(("127.0.0.1", self.forward_port), timeout=2.0)
        except OSError:
            client.close()
            return
        upstream.settimeout(None)
        for s in (client, upstream):
            s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with self._lock:
            self._pairs[client], self._pairs[upstream] = upstream, client

    def _pump(self, sock: socket.socket) -> None:
        with self._lock:
            other = self._pairs.get(sock)
        try:
            data = sock.recv(65536)
        except OSError:
            data = b""
        if not data or other is None:
            self._close(sock)
            return
        if self.is_down:
            self.counters.dropped += len(data)
            return
        try:
            other.sendall(data)
            self.counters.forwarded += len(data)
        except OSError:
            self._close(sock)

    def _close(self, sock: socket.socket) -> None:
        with self._lock:
            other = self._pairs.pop(sock, None)
            if other is not None:
                self._pairs.pop(other, None)
        for s in (sock, other):
            if s is not None:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass


def relay_for(url: str, free_udp: int, free_tcp: int) -> tuple[Relay, str]:
    """A MAVLink relay in front of the companion's ``url``: the relay and the URL the companion uses instead.

    ``udpin:H:P`` (the autopilot sends to P): the relay takes P, the companion listens on ``free_udp``;
    ``tcp:H:P`` (the autopilot serves P): the relay serves ``free_tcp`` and connects to P.
    """
    proto, _host, port = url.split(":")
    if proto == "udpin":
        return UdpRelay(int(port), free_udp), f"udpin:127.0.0.1:{free_udp}"
    if proto == "tcp":
        return TcpRelay(free_tcp, int(port), "mavlink relay"), f"tcp:127.0.0.1:{free_tcp}"
    raise ValueError(f"no relay for MAVLink URL {url!r} (udpin or tcp)")


@dataclass
class Injection:
    """One fault's schedule and what was done, in mission time (s)."""

    spec: FaultSpec
    started_s: float | None = None
    ended_s: float | None = None
    started_wall_s: float | None = None
    notes: list[str] = field(default_factory=list)

    def to_json(self) -> dict:
        return {
            **self.spec.to_json(),
            "started_s": self.started_s,
            "ended_s": self.ended_s,
            "started_wall_s": self.started_wall_s,
            "notes": self.notes,
        }


class FaultSchedule:
    """Starts and ends the runner's faults at their mission times.

    ``actions`` maps a fault kind to ``(start, end)`` callables; kinds without an
    entry (the planner faults, injected inside the companion's planner wrapper)
    are only timed here. :meth:`tick` is called with the mission time.
    """

    def __init__(self, faults: tuple[FaultSpec, ...], actions: dict[FaultKind, tuple[Callable, Callable]]) -> None:
        self.injections = [Injection(f) for f in sorted(faults, key=lambda f: f.start_s)]
        self.actions = actions

    def tick(self, mission_time_s: float) -> None:
        for inj in self.injections:
            start, end = self.actions.get(inj.spec.kind, (None, None))
            if inj.started_s is None and mission_time_s >= inj.spec.start_s:
                inj.started_s, inj.started_wall_s = mission_time_s, time.time()
                log.warning("fault %s starts at mission time %.1f s", inj.spec.text, mission_time_s)
                if start is not None:
                    note = start(inj.spec)
                    if note:
                        inj.notes.append(note)
            if inj.started_s is not None and inj.ended_s is None and mission_time_s >= inj.spec.end_s:
                inj.ended_s = mission_time_s
                if end is not None:
                    note = end(inj.spec)
                    if note:
                        inj.notes.append(note)

    @property
    def pending(self) -> bool:
        return any(i.ended_s is None for i in self.injections)
