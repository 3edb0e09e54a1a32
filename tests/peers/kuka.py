"""Interop peers for the RSI link, written for the tests from the protocol alone.

Nothing here imports the project: its own XML building and parsing, its own clock, its own
forward kinematics of the KR 5 sixx R850 (SPEC Sec. 4.4's DH table, KUKA axis senses) and
the racket tool as the shipped KRL sets ``$TOOL``. Two controllers and a spoofer:

* ``clocked``: a KR C4-like controller. Sends every cycle on its own clock whether or not the
  last reply came; IPOC rises by the cycle in ms; a reply counts when it echoes the IPOC of
  the datagram just sent and its kernel arrival stamp is before the next tick (else late;
  never answered: missing); ``<Delay D>`` counts late and missing replies; after ``timeout``
  of them in a row it stops (RSITimeout). HOLDON: a cycle without a valid reply keeps the
  last correction (relative mode applies it again).
* ``lockstep``: a ROS-Industrial-simulator-like one. Sends the next datagram only after the
  reply (paced to the cycle), IPOC + 1 each time, and fails on a reply without the
  correction element it requires (``AK`` in joint mode, ``RKorr`` in Cartesian mode).
* the spoofer: valid ``<Rob>`` datagrams from another socket; any answer it gets is a fault.

In joint mode the axes follow AK at once and ``RIst`` is their forward kinematics; in
Cartesian mode ``RIst`` follows RKorr and the axes stay where RSI started.

Run as a script against a live responder (``juggler serve`` on the real rig, say)::

    python -m tests.peers.kuka --port 49152 --seconds 30 --mode joint [--peer lockstep]

prints a JSON summary: datagrams sent, replies parsed, late, missing, stops, last reply.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import select
import socket
import struct
import sys
import threading
import time
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field

# KR 5 sixx R850, modified DH (Craig), mm / deg: alpha(i-1), a(i-1), d(i), theta offset
DH = (
    (0.0, 0.0, 335.0, 0.0),
    (-90.0, 75.0, 0.0, 0.0),
    (0.0, 365.0, 0.0, -90.0),
    (-90.0, 90.0, 405.0, 0.0),
    (90.0, 0.0, 0.0, 0.0),
    (-90.0, 0.0, 80.0, 180.0),
)
AXIS_SIGN = (-1.0, 1.0, 1.0, -1.0, 1.0, -1.0)  # KUKA axis value = sign * DH angle
# the shipped KRL's $TOOL (racket face centre on its 45° handle) and start position
TOOL = (0.0, 0.0, 100.0, 0.0, -45.0, 180.0)
HOME_AXES = (0.0, -106.3707, 133.9774, 0.0, 17.3934, 180.0)
AXES = ("A1", "A2", "A3", "A4", "A5", "A6")
POSE = ("X", "Y", "Z", "A", "B", "C")
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)


# -- kinematics (plain lists, 4x4 row-major) ------------------------------------------------
def _mul(a: list[list[float]], b: list[list[float]]) -> list[list[float]]:
    return [[sum(a[i][k] * b[k][j] for k in range(4)) for j in range(4)] for i in range(4)]


def _frame(x: float, y: float, z: float, a: float, b: float, c: float) -> list[list[float]]:
    """KUKA frame (mm, deg): translation, then Rz(A) Ry(B) Rx(C)."""
    ca, sa = math.cos(math.radians(a)), math.sin(math.radians(a))
    cb, sb = math.cos(math.radians(b)), math.sin(math.radians(b))
    cc, sc = math.cos(math.radians(c)), math.sin(math.radians(c))
    return [
        [ca * cb, ca * sb * sc - sa * cc, ca * sb * cc + sa * sc, x],
        [sa * cb, sa * sb * sc + ca * cc, sa * sb * cc - ca * sc, y],
        [-sb, cb * sc, cb * cc, z],
        [0.0, 0.0, 0.0, 1.0],
    ]


def _abc(t: list[list[float]]) -> tuple[float, float, float]:
    b = math.asin(max(-1.0, min(1.0, -t[2][0])))
    a = math.atan2(t[1][0], t[0][0])
    c = math.atan2(t[2][1], t[2][2])
    return math.degrees(a), math.degrees(b), math.degrees(c)


def tcp_pose(axes: list[float], tool: tuple[float, ...] = TOOL) -> list[float]:
    """KUKA axes A1..A6 (deg) → the tool's X, Y, Z (mm), A, B, C (deg) in the robot base."""
    t = [[1.0 if i == j else 0.0 for j in range(4)] for i in range(4)]
    for (alpha, a, d, offset), axis, sign in zip(DH, axes, AXIS_SIGN, strict=True):
        al, th = math.radians(alpha), math.radians(sign * axis + offset)
        ca, sa, ct, st = math.cos(al), math.sin(al), math.cos(th), math.sin(th)
        link = [
            [ct, -st, 0.0, a],
            [st * ca, ct * ca, -sa, -sa * d],
            [st * sa, ct * sa, ca, ca * d],
            [0.0, 0.0, 0.0, 1.0],
        ]
        t = _mul(t, link)
    t = _mul(t, _frame(*tool))
    return [t[0][3], t[1][3], t[2][3], *_abc(t)]


# -- the wire ---------------------------------------------------------------------------------
def _attrs(keys: tuple[str, ...], values: list[float]) -> str:
    return " ".join(f'{k}="{v:.4f}"' for k, v in zip(keys, values, strict=True))


def rob_datagram(ipoc: int, pose: list[float], axes: list[float], delay: int) -> bytes:
    """A ``<Rob>`` as a KR C4 with the shipped SEND list sends it."""
    return (
        f'<Rob TYPE="KUKA"><RIst {_attrs(POSE, pose)}/><RSol {_attrs(POSE, pose)}/>'
        f"<AIPos {_attrs(AXES, axes)}/><ASPos {_attrs(AXES, axes)}/>"
        f'<Delay D="{delay}"/><IPOC>{ipoc}</IPOC></Rob>'
    ).encode("ascii")


@dataclass
class Reply:
    ipoc: int
    sen_type: str
    values: list[float] | None  # the required correction element's values
    estr: str | None
    tags: list[str]


def parse_reply(data: bytes, element: str) -> Reply:
    """A ``<Sen>`` reply; ValueError when it is not one."""
    root = ET.fromstring(data.decode("ascii"))
    if root.tag != "Sen":
        raise ValueError(f"root <{root.tag}>, not <Sen>")
    ipoc_el = root.find("IPOC")
    if ipoc_el is None or ipoc_el.text is None:
        raise ValueError("no <IPOC>")
    keys = AXES if element == "AK" else POSE
    el = root.find(element)
    values = None if el is None else [float(el.attrib[k]) for k in keys]
    estr_el = root.find("EStr")
    return Reply(
        ipoc=int(ipoc_el.text),
        sen_type=root.attrib.get("Type", ""),
        values=values,
        estr=None if estr_el is None else (estr_el.text or ""),
        tags=[child.tag for child in root],
    )


# -- the peers --------------------------------------------------------------------------------
@dataclass
class Summary:
    peer: str
    mode: str
    sent: int = 0
    parsed: int = 0  # valid replies to the datagram just sent, in time
    late: int = 0
    missing: int = 0
    bad: int = 0  # replies that did not parse or lacked the required element
    stale: int = 0  # replies with another IPOC than the one awaited
    stops: list[str] = field(default_factory=list)
    last_reply: dict | None = None
    final_pose: list[float] | None = None
    final_axes: list[float] | None = None
    spoofer: dict | None = None
    source_port: int = 0


class _Robot:
    """The state both controllers share: where RSI started and the correction in force."""

    def __init__(self, mode: str, relative: bool) -> None:
        self.mode, self.relative = mode, relative
        self.element = "AK" if mode == "joint" else "RKorr"
        self.start_axes = list(HOME_AXES)
        self.start_pose = tcp_pose(self.start_axes)
        self.total = [0.0] * 6
        self.last = [0.0] * 6

    def apply(self, values: list[float]) -> None:
        self.last = values
        self.total = (
            [a + b for a, b in zip(self.total, values, strict=True)] if self.relative else values
        )

    def hold(self) -> None:  # HOLDON="1": the last value stays in force
        if self.relative:
            self.apply(self.last)

    @property
    def axes(self) -> list[float]:
        if self.mode != "joint":
            return list(self.start_axes)
        return [a + b for a, b in zip(self.start_axes, self.total, strict=True)]

    @property
    def pose(self) -> list[float]:
        if self.mode == "joint":
            return tcp_pose(self.axes)
        return [a + b for a, b in zip(self.start_pose, self.total, strict=True)]


def _socket() -> socket.socket:
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("", 0))
    sock.setblocking(False)
    if sys.platform.startswith("linux"):
        sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    return sock


def _receive(sock: socket.socket) -> list[tuple[bytes, float]]:
    """Queued datagrams with their arrival time (kernel stamp, monotonic s)."""
    out = []
    while True:
        try:
            data, anc, _flags, _addr = sock.recvmsg(65536, 64)
        except BlockingIOError:
            return out
        except OSError:
            return out
        stamp = None
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("@qq", payload[:16])
                stamp = sec + nsec * 1e-9
        now_wall, now = time.time(), time.monotonic()
        out.append((data, now if stamp is None else now - (now_wall - stamp)))


def _realtime(priority: int | None) -> None:
    if priority is None:
        return
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        pass


def run_clocked(
    address: tuple[str, int],
    seconds: float,
    mode: str = "joint",
    cycle_ms: int = 4,
    timeout: int = 100,
    relative: bool = False,
    sen_type: str = "ImFree",
    on_start=None,
) -> Summary:
    """The KR C4-like controller for ``seconds`` (or until it stops); see the module docstring."""
    robot = _Robot(mode, relative)
    summary = Summary("clocked", mode)
    cycle = cycle_ms * 1e-3
    sock = _socket()
    summary.source_port = sock.getsockname()[1]
    if on_start is not None:
        on_start(summary.source_port)
    ipoc = 4_000_000 + cycle_ms
    delay = consecutive = 0
    not_in_time = 0
    awaiting: int | None = None  # IPOC of the datagram sent last, until its reply came
    sent_at: dict[int, float] = {}  # IPOC → when it was sent (the recent ones)
    replied: set[int] = set()
    t_tick = time.monotonic()
    t_end = t_tick + seconds
    try:
        while t_tick < t_end:
            if awaiting is not None:  # the last cycle passed without its reply
                not_in_time += 1
                delay += 1
                consecutive += 1
                robot.hold()
                if consecutive >= timeout:
                    summary.stops.append(f"RSITimeout: {consecutive} late or missing in a row")
                    break
            sock.sendto(rob_datagram(ipoc, robot.pose, robot.axes, delay), address)
            sent_at[ipoc] = t_tick
            summary.sent += 1
            awaiting = ipoc
            deadline = t_tick + cycle
            while True:
                select.select([sock], [], [], max(0.0, deadline - time.monotonic()))
                # kernel stamps judge the arrival: a reply read late by this process that
                # came in time is in time
                for data, t_arrival in _receive(sock):
                    try:
                        reply = parse_reply(data, robot.element)
                    except (ValueError, KeyError, ET.ParseError, UnicodeDecodeError):
                        summary.bad += 1
                        continue
                    if reply.ipoc not in sent_at or reply.ipoc in replied:
                        summary.stale += 1
                        continue
                    replied.add(reply.ipoc)
                    if reply.ipoc != awaiting or t_arrival > sent_at[reply.ipoc] + cycle:
                        summary.late += 1  # its cycle is over (counted at the tick)
                        continue
                    if reply.values is None or reply.sen_type != sen_type:
                        summary.bad += 1  # a malformed reply is no reply
                        continue
                    awaiting = None
                    consecutive = 0
                    summary.parsed += 1
                    summary.last_reply = asdict(reply)
                    if reply.estr is not None and reply.estr.startswith("Error:"):
                        summary.stops.append(f"EStr: {reply.estr}")
                        return summary
                    robot.apply(reply.values)
                if time.monotonic() >= deadline:
                    break
            # the controller's own clock: ticks this process overslept are skipped, but the
            # IPOC counts them (the responder sees a gap, as after lost datagrams)
            t_tick = deadline
            behind = int((time.monotonic() - t_tick) // cycle)
            if behind > 0:
                t_tick += behind * cycle
                ipoc += behind * cycle_ms
            ipoc += cycle_ms
            if len(sent_at) > 4096:
                keep = sorted(sent_at)[-1024:]
                sent_at = {k: sent_at[k] for k in keep}
                replied = {k for k in replied if k in sent_at}
        else:  # the run's time is up: the last cycle, too, may have passed without its reply
            if awaiting is not None:
                not_in_time += 1
    finally:
        sock.close()
        summary.missing = not_in_time - summary.late
        summary.final_pose, summary.final_axes = robot.pose, robot.axes
    return summary


def run_lockstep(
    address: tuple[str, int],
    seconds: float,
    mode: str = "joint",
    cycle_ms: int = 4,
    relative: bool = False,
    sen_type: str = "ImFree",
    reply_timeout_s: float = 1.0,
    on_start=None,
) -> Summary:
    """The ROS-I-simulator-like controller; see the module docstring."""
    robot = _Robot(mode, relative)
    summary = Summary("lockstep", mode)
    cycle = cycle_ms * 1e-3
    sock = _socket()
    summary.source_port = sock.getsockname()[1]
    if on_start is not None:
        on_start(summary.source_port)
    ipoc = 0
    t_end = time.monotonic() + seconds
    t_next = time.monotonic()
    try:
        while time.monotonic() < t_end:
            sock.sendto(rob_datagram(ipoc, robot.pose, robot.axes, summary.missing), address)
            summary.sent += 1
            deadline = time.monotonic() + reply_timeout_s
            reply = None
            while reply is None and time.monotonic() < deadline:
                select.select([sock], [], [], max(0.0, deadline - time.monotonic()))
                for data, _t in _receive(sock):
                    try:
                        got = parse_reply(data, robot.element)
                    except (ValueError, KeyError, ET.ParseError, UnicodeDecodeError):
                        summary.bad += 1
                        continue
                    if got.ipoc != ipoc:
                        summary.stale += 1
                        continue
                    reply = got
            if reply is None:
                summary.missing += 1
                continue  # as the ROS-I simulator: try again with the same IPOC
            if reply.values is None:
                summary.bad += 1
                summary.stops.append(f"reply without <{robot.element}>: {reply.tags}")
                break
            summary.parsed += 1
            summary.last_reply = asdict(reply)
            robot.apply(reply.values)
            ipoc += 1
            t_next += cycle
            pause = t_next - time.monotonic()
            if pause > 0:
                time.sleep(pause)
            else:
                t_next = time.monotonic()
    finally:
        sock.close()
        summary.final_pose, summary.final_axes = robot.pose, robot.axes
    return summary


class Spoofer:
    """Valid ``<Rob>`` datagrams at ``rate_hz`` from its own socket (own thread), from
    ``start_after_s`` on (once the controller holds the session); counts every answer."""

    def __init__(
        self, address: tuple[str, int], rate_hz: float = 83.0, start_after_s: float = 0.5
    ) -> None:
        self.address, self.period, self.start_after_s = address, 1.0 / rate_hz, start_after_s
        self.sent = self.replies = 0
        self._stop = threading.Event()
        self._sock = _socket()
        self._thread = threading.Thread(target=self._run, name="rsi-spoofer", daemon=True)

    def _run(self) -> None:
        ipoc = 1
        axes = list(HOME_AXES)
        pose = tcp_pose(axes)
        if self._stop.wait(self.start_after_s):
            return
        t_next = time.monotonic()
        while not self._stop.is_set():
            self._sock.sendto(rob_datagram(ipoc, pose, axes, 0), self.address)
            self.sent += 1
            ipoc += 12
            t_next += self.period
            self._stop.wait(max(0.0, t_next - time.monotonic()))
            self.replies += len(_receive(self._sock))

    def __enter__(self) -> Spoofer:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        time.sleep(0.05)  # a last answer in flight would still count
        self.replies += len(_receive(self._sock))
        self._sock.close()

    def summary(self) -> dict:
        return {"sent": self.sent, "replies": self.replies}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m tests.peers.kuka", description=__doc__.split("\n")[0]
    )
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--mode", choices=("joint", "cartesian"), default="joint")
    p.add_argument("--peer", choices=("clocked", "lockstep"), default="clocked")
    p.add_argument("--cycle-ms", type=int, default=4)
    p.add_argument("--timeout", type=int, default=100, help="clocked: late replies before stop")
    p.add_argument("--relative", action="store_true", help="RSI_ON(#RELATIVE) corrections")
    p.add_argument("--sen-type", default="ImFree")
    p.add_argument("--spoof-hz", type=float, default=0.0, help="run a spoofer at this rate")
    p.add_argument("--realtime", type=int, default=None, help="SCHED_FIFO priority, if allowed")
    args = p.parse_args(argv)
    _realtime(args.realtime)
    address = (args.host, args.port)
    kwargs = {
        "mode": args.mode,
        "cycle_ms": args.cycle_ms,
        "relative": args.relative,
        "sen_type": args.sen_type,
        "on_start": lambda port: print(json.dumps({"source_port": port}), flush=True),
    }
    spoofer = Spoofer(address, args.spoof_hz) if args.spoof_hz > 0 else None
    if spoofer is not None:
        spoofer.__enter__()
    try:
        if args.peer == "clocked":
            summary = run_clocked(address, args.seconds, timeout=args.timeout, **kwargs)
        else:
            summary = run_lockstep(address, args.seconds, **kwargs)
    finally:
        if spoofer is not None:
            spoofer.__exit__()
            summary_spoof = spoofer.summary()
    if spoofer is not None:
        summary.spoofer = summary_spoof
    print(json.dumps(asdict(summary)), flush=True)
    return 0 if not summary.stops and summary.bad == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
