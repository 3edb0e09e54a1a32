"""Transports between the PC-side responder and a robot controller: UDP and in-process."""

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
    from ._sim_controller import SimKukaController

Address = tuple[str, int]

# Linux: the kernel stamps each datagram on arrival (CLOCK_REALTIME, struct timespec), so the
# reply latency includes the time the responder thread took to wake up — the honest figure.
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_TIMESPEC = struct.Struct("@qq")


class DatagramHandler(Protocol):
    def handle(self, datagram: bytes, t: float, source: object = None) -> bytes | None: ...

    def handle_frame(self, frame: RobFrame, t: float, source: object = None) -> SenFrame | None: ...


class UdpTransport:
    """The PC's UDP socket: bound (listening) before RSI starts on the robot; every reply goes
    to the source address of the datagram it answers (the robot's port changes per RSI start)."""

    def __init__(self, host: str, port: int) -> None:
        self.host, self.port = host, port
        self._sock: socket.socket | None = None
        self._kernel_stamps = False

    @property
    def address(self) -> Address:
        if self._sock is None:
            raise RuntimeError("UdpTransport: not open")
        return self._sock.getsockname()[:2]

    def open(self) -> Address:
        """Bind the socket; returns the bound (host, port) (port 0 picks a free one)."""
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
            sock.setblocking(False)
            if sys.platform.startswith("linux"):
                try:
                    sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
                    self._kernel_stamps = True
                except OSError:
                    self._kernel_stamps = False
        except OSError:
            sock.close()
            raise
        self._sock = sock
        return self.address

    def receive(self, timeout_s: float) -> tuple[bytes, Address, int] | None:
        """Next datagram, its source and its arrival time (``time.time_ns()`` clock), or None
        after ``timeout_s``. Oversized datagrams arrive truncated to one byte over the cap, so
        the codec refuses them."""
        sock = self._sock
        if sock is None:
            raise RuntimeError("UdpTransport: not open")
        ready, _, _ = select.select([sock], [], [], timeout_s)
        if not ready:
            return None
        try:
            data, anc, _flags, addr = sock.recvmsg(MAX_DATAGRAM_BYTES + 1, 64)
        except OSError:  # nothing after all, or an ICMP error from a vanished peer
            return None
        arrival_ns = 0
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = _TIMESPEC.unpack(payload[:16])
                arrival_ns = sec * 1_000_000_000 + nsec
        if arrival_ns == 0:
            arrival_ns = time.time_ns()
        return data, addr[:2], arrival_ns

    def send(self, data: bytes, addr: Address) -> None:
        if self._sock is None:
            raise RuntimeError("UdpTransport: not open")
        try:
            self._sock.sendto(data, addr)
        except (BlockingIOError, OSError):
            pass  # a full buffer or a vanished peer is a lost datagram, as on the wire

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None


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

    def exchange(self, controller: SimKukaController, t: float) -> object | None:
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
