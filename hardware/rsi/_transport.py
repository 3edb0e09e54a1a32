"""Transports between the PC-side responder and a robot controller: UDP and in-process.

A transport knows the two ends only by the interfaces below (``DatagramHandler`` for the
responder, ``ControllerEnd`` for the controller's side of an in-process exchange); the
simulated controller is one implementation, and it depends on this module, not the reverse.
"""

from __future__ import annotations

import select
import socket
import struct
import sys
import time
from typing import TYPE_CHECKING, Protocol

from ._codec import MAX_DATAGRAM_BYTES

if TYPE_CHECKING:
    from ._codec import RobFrame, SenFrame

Address = tuple[str, int]

# Linux: the kernel stamps each datagram on arrival (CLOCK_REALTIME, struct timespec), so the
# reply latency includes the time the responder thread took to wake up — the honest figure.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@qq")


class DatagramHandler(Protocol):
    def handle(self, datagram: bytes, t: float, source: object = None) -> bytes | None: ...

    def handle_frame(self, frame: RobFrame, t: float, source: object = None) -> SenFrame | None: ...


class ControllerEnd(Protocol):
    """The controller's side of ``InProcessTransport.exchange``: its datagram of a cycle
    (bytes, or the decoded frame), the reply back, and its RSI session number (a new one
    per RSI start: the responder tells sessions apart by their source)."""

    session: int

    def step(self, t: float) -> bytes | None: ...

    def receive(self, reply: bytes | None, t: float) -> None: ...

    def step_frame(self, t: float) -> RobFrame | None: ...

    def receive_frame(self, sen: SenFrame | None, t: float) -> None: ...


class UdpTransport:
    """The PC's UDP socket: bound (listening) before RSI starts on the robot; every reply goes
    to the source address of the datagram it answers (the robot's port changes per RSI start).

    Once a session is known, ``pin(source)`` opens a second socket on the same address
    connected to that source (``SO_REUSEPORT``, Linux): the kernel queues the peer's
    datagrams there, apart from everything else, so a flood from other sources neither
    fills the peer's queue nor delays reading it. Other datagrams stay on the listening
    socket, read at most ``budget`` per datagram of the peer. Without ``SO_REUSEPORT``
    everything arrives on the one socket (the same logic, less isolation)."""

    def __init__(self, host: str, port: int, budget: int = 32) -> None:
        self.host, self.port = host, port
        self.budget = budget
        self._sock: socket.socket | None = None
        self._pinned: socket.socket | None = None
        self._pinned_to: Address | None = None
        self._reuse = hasattr(socket, "SO_REUSEPORT")
        self._credit = budget  # listening-socket datagrams still to read before the peer's next

    @property
    def address(self) -> Address:
        if self._sock is None:
            raise RuntimeError("UdpTransport: not open")
        return self._sock.getsockname()[:2]

    @property
    def is_open(self) -> bool:
        return self._sock is not None

    def open(self) -> Address:
        """Bind the socket; returns the bound (host, port) (port 0 picks a free one).
        Raises OSError (errno set, e.g. EADDRINUSE) when it cannot — also when another
        responder holds the port: a plain bind first proves it free, since two sockets that
        both ask for ``SO_REUSEPORT`` would share the port (and the robot's datagrams)."""
        port = self.port
        if self._reuse:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
                probe.bind((self.host, port))
                port = probe.getsockname()[1]
        sock = self._new_socket()
        try:
            sock.bind((self.host, port))
        except OSError:
            sock.close()
            raise
        self._sock = sock
        return self.address

    def adopt(self, fd: int) -> Address:
        """Take over a socket bound elsewhere (the responder process gets its parent's)."""
        sock = socket.socket(fileno=fd)
        sock.setblocking(False)
        _stamp(sock)
        self._sock = sock
        self.host, self.port = self.address
        return self.address

    def fileno(self) -> int:
        if self._sock is None:
            raise RuntimeError("UdpTransport: not open")
        return self._sock.fileno()

    def _new_socket(self) -> socket.socket:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            if self._reuse:
                try:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
                except OSError:
                    self._reuse = False
            sock.setblocking(False)
            _stamp(sock)
        except OSError:
            sock.close()
            raise
        return sock

    def pin(self, source: Address) -> None:
        """Queue ``source``'s datagrams apart from the rest (see the class docstring)."""
        if self._sock is None or not self._reuse or source == self._pinned_to:
            return
        self.unpin()
        sock = self._new_socket()
        try:
            sock.bind(self.address)
            sock.connect(source)
        except OSError:  # no isolation, still correct: everything stays on one socket
            sock.close()
            return
        self._pinned, self._pinned_to = sock, source

    def unpin(self) -> None:
        if self._pinned is not None:
            self._pinned.close()
        self._pinned = self._pinned_to = None

    def receive_batch(self, timeout_s: float) -> tuple[list[Datagram], list[Datagram]]:
        """Wait up to ``timeout_s``; then every datagram queued from the pinned source and up
        to ``budget`` from the listening socket (none when its budget for this cycle of the
        peer is spent): ``(pinned, others)``, each ``(data, source, arrival_ns)`` in order.
        Oversized datagrams arrive truncated to one byte over the cap (the codec refuses them)."""
        sock = self._sock
        if sock is None:
            raise RuntimeError("UdpTransport: not open")
        pinned = self._pinned
        watch = [sock] if pinned is None else [pinned, sock] if self._credit > 0 else [pinned]
        ready, _, _ = select.select(watch, [], [], timeout_s)
        if not ready:
            self._credit = self.budget
            return [], []
        mine = _drain(pinned, _PEER_BATCH) if pinned is not None else []
        if mine:
            self._credit = self.budget
        others: list[Datagram] = []
        if sock in ready and self._credit > 0:
            others = _drain(sock, self._credit)
            if pinned is not None:
                self._credit -= len(others)
        return mine, others

    def receive(self, timeout_s: float) -> Datagram | None:
        """The next datagram (one: the rest stay queued), or None after ``timeout_s`` — the
        simulated controller's side, which pins nothing."""
        sock = self._sock
        if sock is None:
            raise RuntimeError("UdpTransport: not open")
        socks = [sock] if self._pinned is None else [self._pinned, sock]
        ready, _, _ = select.select(socks, [], [], timeout_s)
        for s in ready:
            got = _drain(s, 1)
            if got:
                return got[0]
        return None

    def send(self, data: bytes, addr: Address) -> None:
        if self._sock is None:
            raise RuntimeError("UdpTransport: not open")
        try:
            if self._pinned is not None and addr == self._pinned_to:
                self._pinned.send(data)
            else:
                self._sock.sendto(data, addr)
        except OSError:
            pass  # a full buffer or a vanished peer is a lost datagram, as on the wire

    def close(self) -> None:
        self.unpin()
        if self._sock is not None:
            self._sock.close()
            self._sock = None
        self._credit = self.budget


Datagram = tuple[bytes, Address, int]
_PEER_BATCH = 1024  # the pinned source's datagrams read per wake (a real controller: one)


def _stamp(sock: socket.socket) -> None:
    if sys.platform.startswith("linux"):
        try:
            sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
        except OSError:
            pass


def _drain(sock: socket.socket, limit: int) -> list[Datagram]:
    """Up to ``limit`` queued datagrams, with their kernel arrival stamps (else now)."""
    out: list[Datagram] = []
    recvmsg = sock.recvmsg
    errors = 0
    while len(out) < limit:
        try:
            data, anc, _flags, addr = recvmsg(MAX_DATAGRAM_BYTES + 1, 64)
        except BlockingIOError:
            break
        except OSError:  # an ICMP error from a vanished peer is reported once per error
            errors += 1
            if errors > 4:
                break
            continue
        arrival_ns = 0
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = _TIMESPEC.unpack(payload[:16])
                arrival_ns = sec * 1_000_000_000 + nsec
        out.append((data, addr[:2], arrival_ns or time.time_ns()))
    return out


class InProcessTransport:
    """Batch runs on virtual time: no sockets, no threads. The owner calls ``exchange`` once
    per controller cycle; the responder answers synchronously.

    ``encode=False`` (the batch default) hands the decoded datagrams across — the same
    responder and controller logic, without formatting and parsing XML twice a cycle (the
    wire's 1e-4 mm / deg rounding is the only difference); ``encode=True`` goes through the
    codec both ways, byte for byte what UDP would carry."""

    def __init__(self, encode: bool = False) -> None:
        self.encode = encode
        self._handler: DatagramHandler | None = None

    def attach(self, handler: DatagramHandler) -> None:
        self._handler = handler

    def detach(self) -> None:
        self._handler = None

    def exchange(self, controller: ControllerEnd, t: float) -> object | None:
        """One cycle at time ``t`` s: the controller's datagram, the reply, back to it.
        Returns the reply (bytes when encoding, else its decoded ``SenFrame``) or None."""
        handler = self._handler
        if handler is None:
            raise RuntimeError("InProcessTransport: no responder attached (start() it first)")
        if self.encode:
            step, answer, receive = controller.step, handler.handle, controller.receive
        else:
            step, answer, receive = (
                controller.step_frame,
                handler.handle_frame,
                controller.receive_frame,
            )
        sent = step(t)
        if sent is None:
            return None
        reply = answer(sent, t, ("in-process", controller.session))  # type: ignore[arg-type]
        receive(reply, t)  # type: ignore[arg-type]
        return reply
