"""The digital twin: the simulated rig as external hardware, for ``juggler serve`` on the real rig.

One process runs the simulated world, its two cameras and its KUKA controller
(``hardware.sim.SimulatedRig``) and meets the runtime only through real interfaces:

* **RSI over UDP**, sent as a KR C4 sends it: the controller's own clock, IPOC rising by the
  cycle, ``Delay``, a stop after ``Timeout`` missing replies, a new source port per session.
  Its datagrams pass a *cable* (:class:`UdpCable`, a relay that keeps each session's port and
  can be pulled: nothing crosses either way).
* **Two network cameras**: MJPEG over HTTP (``hardware.sim.MjpegCameraServer``), which the
  runtime opens with the same ``OpenCvCameraPair`` and settings it uses for IP cameras.

The twin plays the people in the lab too: it throws balls (``--throws N --interval S``, the
first ``--settle S`` after the link is up), catches the ball by hand after ``--bounces`` hits
(so throws do not overlap), and restarts RSI on the pendant after the controller stopped. What
really happened (throws, caught, bounces per throw, RSI cycles, late replies, stops) is written
to ``--report`` when it exits. The runtime never sees the twin's state.

Control routes for tests, on the camera server: ``POST /twin/cameras`` and ``POST /twin/rsi``
with ``{"on": false}`` (unplug the cameras, pull the RSI cable) or ``{"on": true}``;
``GET /twin/status``.
"""

from __future__ import annotations

import json
import logging
import select
import socket
import threading
import time
from dataclasses import asdict, dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any

import tomli_w

from core.settings import Settings
from hardware.sim import MjpegCameraServer, SimulatedRig

log = logging.getLogger(__name__)

BOUNCE_MIN_UP_M_S = 1.0  # a racket contact that sends the ball up at least this fast is a bounce
THROW_TIMEOUT_S = 30.0
RSI_RESTART_S = 2.0  # the operator restarts RSI this long after the controller stopped
CAMERA_LATENCY_S = 0.003  # trigger → arrival on loopback: render, JPEG both ways, transport


class UdpCable:
    """A UDP relay between the twin's controller and the PC, one outbound socket per
    controller source port (so every RSI session still comes from its own port).
    ``pulled``: nothing crosses, either way."""

    def __init__(self, pc: tuple[str, int]) -> None:
        self.pc = pc
        self.pulled = False
        self._inbound = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._inbound.bind(("127.0.0.1", 0))
        self._outbound: dict[tuple[str, int], socket.socket] = {}
        self._used: dict[tuple[str, int], float] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.forwarded = 0

    @property
    def address(self) -> tuple[str, int]:
        """Where the controller sends (it takes this for the PC's address)."""
        host, port = self._inbound.getsockname()[:2]
        return str(host), int(port)

    def start(self) -> None:
        self._thread = threading.Thread(target=self._run, name="twin-cable", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for s in (self._inbound, *self._outbound.values()):
            s.close()

    def _run(self) -> None:
        back: dict[socket.socket, tuple[str, int]] = {}
        while not self._stop.is_set():
            now = time.monotonic()
            for addr in [a for a, t in self._used.items() if now - t > 10.0]:
                old = self._outbound.pop(addr)  # an RSI session long over
                del self._used[addr], back[old]
                old.close()
            socks = [self._inbound, *self._outbound.values()]
            ready, _, _ = select.select(socks, [], [], 0.05)
            for s in ready:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if self.pulled:
                    continue
                try:
                    if s is self._inbound:
                        out = self._outbound.get(addr)
                        if out is None:
                            out = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                            out.bind(("127.0.0.1", 0))
                            self._outbound[addr] = out
                            back[out] = addr
                        self._used[addr] = now
                        out.sendto(data, self.pc)
                        self.forwarded += 1
                    else:
                        self._inbound.sendto(data, back[s])
                except OSError:
                    pass  # a refused port (the PC not listening yet) is a lost datagram


@dataclass
class ThrowResult:
    t: float  # the twin's clock, s
    bounces: int = 0
    caught: bool = False  # the racket met the ball before the floor did
    end: str = "in play"


@dataclass
class TwinReport:
    throws: int = 0
    caught: int = 0
    juggled: int = 0  # throws that reached the target number of bounces
    bounces_target: int = 10
    bounces: list[int] = field(default_factory=list)
    results: list[dict[str, Any]] = field(default_factory=list)
    rsi: dict[str, Any] = field(default_factory=dict)
    cameras: dict[str, Any] = field(default_factory=dict)
    link_up_s: float | None = None  # twin start → the controller's first accepted reply
    wall_s: float = 0.0
    finished: bool = False  # all throws made and ended (else: stopped early)


def _drop_none(tree: Any) -> Any:
    if isinstance(tree, dict):
        return {k: _drop_none(v) for k, v in tree.items() if v is not None}
    if isinstance(tree, list | tuple):
        return [_drop_none(v) for v in tree]
    return tree


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


class Twin:
    """See the module docstring. ``settings``: the simulated rig's (world, cameras, robot);
    ``rsi_port``: where ``juggler serve`` will listen (written to its settings)."""

    def __init__(
        self,
        settings: Settings,
        rsi_port: int,
        stream_port: int = 0,
        throws: int = 0,
        interval_s: float = 10.0,
        settle_s: float = 5.0,
        bounces: int = 10,
    ) -> None:
        self.t0 = time.monotonic()
        self.settings = settings
        self.rsi_port = rsi_port
        self.n_throws, self.interval_s, self.settle_s = throws, interval_s, settle_s
        self.bounces_target = bounces
        sim = settings.sim.model_copy(update={"auto_throw": False})
        self.rig = SimulatedRig(settings.model_copy(update={"sim": sim}), self.now)
        self.cable = UdpCable(("127.0.0.1", rsi_port))
        self.cameras = MjpegCameraServer(
            self.rig.cameras,
            port=stream_port,
            routes={
                "/twin/cameras": self._route_cameras,
                "/twin/rsi": self._route_rsi,
                "/twin/status": self._route_status,
                "/twin/throw": self._route_throw,
            },
        )
        self.report = TwinReport(bounces_target=bounces)
        self._current: ThrowResult | None = None
        self._stop = threading.Event()
        self._done = threading.Event()
        self._thread: threading.Thread | None = None
        self._stopped_at: float | None = None
        self._stop_reasons: list[str] = []
        self._sessions_seen = 1
        self._link_was_up = False
        self._lock = threading.Lock()
        self._throw_asked = threading.Event()  # POST /twin/throw: the next step throws

    def now(self) -> float:
        return time.monotonic() - self.t0

    # -- the settings juggler serve needs ------------------------------------------------------
    def serve_settings(self) -> dict[str, Any]:
        """The settings tree (TOML) for ``juggler serve --config`` to reach this twin."""
        s = self.settings
        rsi = s.robot.rsi
        rsi_tree: dict[str, Any] = {
            "listen_host": "127.0.0.1",
            "listen_port": self.rsi_port,
            "cycle_ms": rsi.cycle_ms,
            "sen_type": rsi.sen_type,
            "correction_mode": rsi.correction_mode,
            "timeout_cycles": rsi.timeout_cycles,
            "max_total_correction_mm": rsi.max_total_correction_mm,
            "max_total_correction_deg": rsi.max_total_correction_deg,
        }
        rsi_tree["correction"] = rsi.correction  # AK or RKorr, as the twin's controller reads
        rsi_tree["peer"] = "127.0.0.1"  # the twin's controller, and nobody else
        rig = s.camera_rig
        cameras = [c.model_dump(mode="json") for c in rig.cameras]
        return _drop_none(
            {
                "robot": {
                    "controller": "kuka",
                    "tool_offset_m": s.robot.tool_offset_m,
                    "racket_radius_m": s.robot.racket_radius_m,
                    "rsi": rsi_tree,
                },
                "camera_rig": {
                    "source": "opencv",
                    "devices": list(self.cameras.urls()),
                    "trigger": "hardware",
                    "embedded_counter": True,
                    "latency_s": CAMERA_LATENCY_S,
                    "rate_hz": rig.rate_hz,
                    "width": rig.width,
                    "height": rig.height,
                    "exposure_s": rig.exposure_s,
                    "cameras": cameras,
                },
                "work_zone": s.work_zone.model_dump(mode="json"),
                "ball": s.ball.model_dump(mode="json"),
            }
        )

    def write_config(self, path: Path) -> None:
        text = (
            "# juggler serve --config for the digital twin (juggler twin): a KUKA controller\n"
            "# over RSI/UDP and two MJPEG network cameras on this machine. The camera models\n"
            "# are the twin's own (a perfect calibration).\n"
        ) + tomli_w.dumps(self.serve_settings())
        path.write_text(text, encoding="utf-8")

    # -- lifecycle --------------------------------------------------------------------------
    def start(self) -> None:
        self.rig.warm_up()
        self.cable.start()
        self.cameras.start()
        self.rig.start(self.cable.address)
        self._thread = threading.Thread(target=self._main, name="twin", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        self._finish_throw("interrupted")
        self._fill_report()
        self.rig.stop()
        self.cameras.stop()
        self.cable.stop()

    def wait(self, timeout_s: float | None = None) -> bool:
        """Until all throws are made and over; True if they are."""
        return self._done.wait(timeout_s)

    # -- what the people in the lab do ------------------------------------------------------
    def _main(self) -> None:
        next_throw: float | None = None
        while not self._stop.wait(0.005):
            try:
                now = self.now()
                self._operate_rsi(now)
                if self.report.link_up_s is None:
                    continue
                if next_throw is None:
                    next_throw = self.report.link_up_s + self.settle_s
                self._follow_throw(now)
                if self._throw_asked.is_set():
                    self._throw(now)  # clears the request as the throw becomes current
                elif self.report.throws < self.n_throws and now >= next_throw:
                    self._finish_throw("still in play at the next throw")
                    self._throw(now)
                    next_throw = now + self.interval_s
                elif self.report.throws >= self.n_throws and self._current is None:
                    self.report.finished = True
                    self._done.set()
            except Exception:  # the twin keeps running; its report says what happened
                log.exception("twin step failed")

    def _operate_rsi(self, now: float) -> None:
        st = self.rig.robot.stats
        up = st.running and st.accepted > 0
        if up and st.cycles > 3 and self.report.link_up_s is None:
            self.report.link_up_s = now
        if up and st.cycles > 3:
            self._link_was_up = True
        if st.running:
            self._stopped_at = None
            return
        if self._stopped_at is None:
            self._stopped_at = now
            if self._link_was_up:
                self._stop_reasons.append(f"{now:.2f} s: {st.stop_reason}")
            self._link_was_up = False
        if now - self._stopped_at >= RSI_RESTART_S and not self.cable.pulled:
            self.rig.robot.restart()  # the operator at the pendant: RSI on again
            self._sessions_seen += 1

    def _throw(self, now: float) -> None:
        with self._lock:  # one step for POST /twin/throw: no moment with neither flag set
            self._current = ThrowResult(t=now)
            self._throw_asked.clear()
        self.rig.take_hits()
        self.rig.throw()
        self.report.throws += 1

    def _follow_throw(self, now: float) -> None:
        cur = self._current
        if cur is None:
            return
        snap = self.rig.snapshot()
        for hit in self.rig.take_hits():
            if snap.floor_hits == 0 and not cur.caught:
                cur.caught = True
            if hit.velocity_out[2] >= BOUNCE_MIN_UP_M_S:
                cur.bounces += 1
            else:
                self.rig.remove_ball()
                self._finish_throw("came to rest on the racket")
                return
            if cur.bounces >= self.bounces_target:
                self.rig.remove_ball()  # caught by hand: the juggle reached its target
                self._finish_throw(f"caught by hand after {cur.bounces} bounces")
                return
        if snap.floor_hits > 0:
            self.rig.remove_ball()
            self._finish_throw("fell to the floor")
        elif snap.state is None:
            self._finish_throw("left play")
        elif now - cur.t > THROW_TIMEOUT_S:
            self.rig.remove_ball()
            self._finish_throw("timed out")

    def _finish_throw(self, end: str) -> None:
        with self._lock:
            cur, self._current = self._current, None
        if cur is None:
            return
        cur.end = end
        self.report.results.append(asdict(cur))
        self.report.bounces.append(cur.bounces)
        self.report.caught += int(cur.caught)
        self.report.juggled += int(cur.bounces >= self.bounces_target)

    def _fill_report(self) -> None:
        st = self.rig.robot.stats
        self.report.rsi = {
            "cycle_ms": self.settings.robot.rsi.cycle_ms,
            "cycles": st.cycles,  # this session's
            "late_replies": st.delay,  # this session's <Delay>: late or missing replies
            "sessions": self._sessions_seen,
            "stops": len(self._stop_reasons),
            "stop_reasons": list(self._stop_reasons),
            "running": st.running,
            "overruns": st.overruns,
        }
        self.report.cameras = {
            "frames": self.cameras.frames,
            "clients": self.cameras.clients,
            "plugged": self.cameras.plugged,
        }
        self.report.wall_s = self.now()

    def write_report(self, path: Path) -> None:
        self._fill_report()
        path.write_text(json.dumps(asdict(self.report), indent=2) + "\n", encoding="utf-8")

    # -- control routes ---------------------------------------------------------------------
    @staticmethod
    def _on(body: bytes) -> bool | None:
        try:
            value = json.loads(body or b"{}").get("on")
        except (ValueError, AttributeError):
            return None
        return value if isinstance(value, bool) else None

    def _route_cameras(self, method: str, body: bytes) -> tuple[int, dict]:
        on = self._on(body)
        if method != "POST" or on is None:
            return HTTPStatus.UNPROCESSABLE_ENTITY, {"detail": 'POST {"on": true|false}'}
        (self.cameras.plug if on else self.cameras.unplug)()
        return HTTPStatus.OK, {"cameras": on}

    def _route_rsi(self, method: str, body: bytes) -> tuple[int, dict]:
        on = self._on(body)
        if method != "POST" or on is None:
            return HTTPStatus.UNPROCESSABLE_ENTITY, {"detail": 'POST {"on": true|false}'}
        self.cable.pulled = not on
        return HTTPStatus.OK, {"rsi": on}

    def _route_throw(self, method: str, body: bytes) -> tuple[int, dict]:
        """A person at the rig throws a ball now (409 while one is in play or the link is
        down): a test or an experiment throws when the PC is ready, not on the clock."""
        if method != "POST":
            return HTTPStatus.METHOD_NOT_ALLOWED, {"detail": "POST"}
        if self.report.link_up_s is None:
            return HTTPStatus.CONFLICT, {"detail": "the robot link is not up yet"}
        with self._lock:
            busy = self._current is not None or self._throw_asked.is_set()
            if not busy:
                self._throw_asked.set()
        if busy:
            return HTTPStatus.CONFLICT, {"detail": "a ball is in play"}
        return HTTPStatus.OK, {"throw": self.report.throws + 1}

    def _route_status(self, method: str, body: bytes) -> tuple[int, dict]:
        st = self.rig.robot.stats
        ball = self.rig.snapshot()
        return HTTPStatus.OK, {
            "t": self.now(),
            "throws": self.report.throws,
            "link_up_s": self.report.link_up_s,
            "robot_running": st.running,
            "robot_stop_reason": st.stop_reason,
            "cable_pulled": self.cable.pulled,
            "cameras_plugged": self.cameras.plugged,
            "ball_in_play": ball.state is not None,
            "racket_hits": ball.racket_hits,
            "results": list(self.report.results),
        }


__all__ = ["Twin", "TwinReport", "UdpCable", "free_udp_port"]
