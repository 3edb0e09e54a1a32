"""RSI responder timing at 4 ms over UDP loopback, with the process loaded like the live app.

The simulated controller runs in its own process (a real robot is another computer, and its
clock must not suffer from the load we put on the responder). The responder runs in this
process next to load threads that do what the live app does:

* vision: two 640×480 frames at 60 Hz — render a noisy soft disc, blur, threshold, contours,
  moments (numpy + OpenCV);
* prediction: a filterpy UKF (9 states, numba RK4 per sigma point) updated at 60 Hz and its
  19 sigma points pushed to the impact plane (numba ``find_impacts``);
* telemetry and recording: a ~2 kB JSON state at 30 Hz encoded and written to a file;

and the controller process mixes malformed datagrams into its own stream while a spoofer in it
sends valid ``<Rob>`` datagrams at 83 Hz from another socket (``peer_kept``: it never got an
answer nor the session; ``foreign_ignored``: what the responder dropped). Each correction mode
runs once (the top-level keys are Cartesian, ``joint`` holds the same for AK corrections),
then the thread responder, then a flood: another process sending valid datagrams as fast as it
can. ``startup_s``: how long the process responder's ``start()`` takes, idle and under the
load, with its real-time priority and without.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
import sys
import tempfile
import threading
import time
from dataclasses import asdict

import numpy as np

from core.settings import Settings

MALFORMED = [
    b"",
    b"<Rob",
    b"<Rob TYPE='KUKA'><RIst X='1'/></Rob>",
    b"<Rob><IPOC>nan</IPOC></Rob>",
    b'<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaaaaaaaa">]><Rob>&a;</Rob>',
    b"\xff\xfe\x00garbage\x00",
    b"<Rob>" + b"<X/>" * 3000 + b"</Rob>",
    b"<Sen Type='ImFree'><IPOC>1</IPOC></Sen>",
]


def _controller_process(
    address: tuple[str, int],
    settings_json: str,
    duration_s: float,
    malformed_hz: float,
    spoof_hz: float,
    conn,
) -> None:
    import socket

    from hardware.rsi import build_rob, raise_priority
    from hardware.sim import SimKukaController

    # a real controller runs on a real-time OS: give the simulated one the same chance
    scheduling = raise_priority(20)
    settings = Settings.model_validate_json(settings_json)
    ctrl = SimKukaController(settings, np.random.default_rng(settings.sim.seed))
    spoofer = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    spoofer.bind(("127.0.0.1", 0))
    spoofer.setblocking(False)
    spoof = build_rob(12, *(np.array([0.5, 0.0, 0.45, 0.0, 0.0, 0.0]),) * 2, *(ctrl.joints,) * 2, 0)
    sent = spoofed = answered = 0
    source = None
    try:
        ctrl.start(address)
        source = ctrl.local_address
        t0 = time.monotonic()
        t_end = t0 + duration_s
        next_bad, next_spoof = t0, t0 + 0.5  # the controller holds the session first
        while (now := time.monotonic()) < t_end:
            if now >= next_bad:
                ctrl.send_raw(MALFORMED[sent % len(MALFORMED)], address)
                sent += 1
                next_bad += 1.0 / malformed_hz
            if now >= next_spoof:
                spoofer.sendto(spoof, address)
                spoofed += 1
                next_spoof += 1.0 / spoof_hz
            try:
                while spoofer.recv(4096):
                    answered += 1
            except BlockingIOError:
                pass
            time.sleep(max(0.0, min(next_bad, next_spoof) - time.monotonic()))
    finally:
        ctrl.stop()
        time.sleep(0.05)
        try:
            while spoofer.recv(4096):
                answered += 1
        except BlockingIOError:
            pass
        spoofer.close()
    conn.send(
        {
            "controller": asdict(ctrl.stats),
            "malformed_sent": sent,
            "spoofed": spoofed,
            "spoof_answered": answered,
            "source": source,
            "scheduling": scheduling,
        }
    )
    conn.close()


_FLOOD = """
import socket, sys, time
s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
addr, data = ("127.0.0.1", int(sys.argv[1])), sys.argv[2].encode()
end = time.monotonic() + float(sys.argv[3])
n = 0
while time.monotonic() < end:
    for _ in range(256):
        try:
            s.sendto(data, addr)
            n += 1
        except OSError:
            pass
print(n)
"""


class _Load:
    """The live app's work, on threads in this process."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.stop = threading.Event()
        self.counts = {"vision_frames": 0, "ukf_updates": 0, "telemetry_messages": 0}
        self._warm = threading.Barrier(4)  # the three loads' first unit of work done, and us
        self.threads = [
            threading.Thread(target=self._guard, args=(f,), name=f"load-{f.__name__}", daemon=True)
            for f in (self._vision, self._prediction, self._telemetry)
        ]

    def _guard(self, fn) -> None:
        try:
            fn()
        except Exception as exc:  # a broken load must not look like a fast responder
            self.counts[f"{fn.__name__}_error"] = repr(exc)
            self._warm.abort()

    def _count(self, key: str) -> None:
        """One unit of work done; the first one tells ``__enter__`` this load is warm."""
        self.counts[key] += 1
        if self.counts[key] == 1:
            try:
                self._warm.wait()
            except threading.BrokenBarrierError:
                pass

    def _tick(self, period: float):
        nxt = time.monotonic()
        while not self.stop.is_set():
            yield
            nxt += period
            self.stop.wait(max(0.0, nxt - time.monotonic()))

    def _vision(self) -> None:
        import cv2

        rng = np.random.default_rng(1)
        yy, xx = np.mgrid[0:480, 0:640].astype(np.float32)
        for _ in self._tick(1.0 / 60.0):
            for _camera in range(2):
                cx, cy = 320 + 80 * rng.standard_normal(), 240 + 60 * rng.standard_normal()
                r2 = (xx - cx) ** 2 + (yy - cy) ** 2
                img = 12.0 + 218.0 / (1.0 + np.exp(np.minimum((np.sqrt(r2) - 6.0) * 1.5, 60.0)))
                img += rng.normal(0.0, 2.0, img.shape).astype(np.float32)
                u8 = np.clip(img, 0, 255).astype(np.uint8)
                blur = cv2.GaussianBlur(u8, (5, 5), 1.0)
                _, bw = cv2.threshold(blur, 100, 255, cv2.THRESH_BINARY)
                contours, _ = cv2.findContours(bw, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
                for c in contours:
                    cv2.moments(c)
                self._count("vision_frames")

    def _prediction(self) -> None:
        from filterpy.kalman import MerweScaledSigmaPoints, UnscentedKalmanFilter

        from core.physics import FlightModel, find_impacts, propagate
        from core.throws import sample_throw

        s = self.settings
        model = FlightModel.from_settings(s.ball, s.air)
        rng = np.random.default_rng(2)
        dt = 1.0 / 60.0

        def fx(x, dt):
            return propagate(x, dt, model, h=dt)

        def hx(x):
            return x[:3]

        pts = MerweScaledSigmaPoints(9, alpha=0.5, beta=2.0, kappa=-6.0)
        while not self.stop.is_set():
            throw = sample_throw(rng, model, np.array(s.controller.target_m), 0.45)
            ukf = UnscentedKalmanFilter(9, 3, dt, hx, fx, pts)
            ukf.x = throw.state + rng.normal(0, 0.05, 9)
            ukf.P = np.diag([1e-4] * 3 + [0.1] * 3 + [100.0] * 3)
            ukf.R = np.eye(3) * 1.5e-3**2
            ukf.Q = np.eye(9) * 1e-6
            truth = throw.state.copy()
            for _ in self._tick(dt):
                truth = propagate(truth, dt, model, h=dt)
                if truth[2] < 0.45:
                    break
                ukf.predict()
                ukf.update(truth[:3] + rng.normal(0, 1.5e-3, 3))
                find_impacts(ukf.sigmas_f, 0.45, model, h=0.02)
                self._count("ukf_updates")

    def _telemetry(self) -> None:
        rng = np.random.default_rng(3)
        with tempfile.TemporaryFile("w+") as fh:
            for _ in self._tick(1.0 / 30.0):
                state = {
                    "t": time.monotonic(),
                    "ball": rng.normal(size=3).tolist(),
                    "estimate": rng.normal(size=9).tolist(),
                    "cov": rng.normal(size=(9, 9)).tolist(),
                    "joints": rng.normal(size=6).tolist(),
                    "latency_ms": {f"stage{i}": float(rng.uniform()) for i in range(8)},
                }
                fh.write(json.dumps(state) + "\n")
                fh.flush()
                self._count("telemetry_messages")

    def __enter__(self) -> _Load:
        """Start the loads and return once each has done its first unit of work (imports
        and compiled kernels loaded: measurements run under the whole load)."""
        for th in self.threads:
            th.start()
        try:
            self._warm.wait(timeout=60.0)
        except threading.BrokenBarrierError:
            pass  # a load failed or is stuck: its _error count says so
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self._warm.abort()
        for th in self.threads:
            th.join(timeout=10.0)


def _measure(
    settings: Settings, mode: str, duration: float, flood: bool = False, spoof_hz: float = 83.0
) -> dict:
    """One run: the responder (``thread`` or ``process``) under load for ``duration`` s, the
    peer pinned to 127.0.0.1 (the simulated rig's) and armed once the controller holds the
    session, the spoofer on the same address; with ``flood`` another process floods the port
    with valid datagrams meanwhile."""
    import subprocess

    from hardware.rsi import RsiResponder, RsiResponderProcess, UdpTransport, build_rob

    rsi = settings.robot.rsi.model_copy(update={"peer": "127.0.0.1"})
    settings = settings.model_copy(update={"robot": settings.robot.model_copy(update={"rsi": rsi})})
    transport = UdpTransport("127.0.0.1", 0)
    responder = (
        RsiResponder(settings, transport)
        if mode == "thread"
        else RsiResponderProcess(settings, transport)
    )
    ctx = mp.get_context("spawn")
    parent, child = ctx.Pipe(duplex=False)
    flooder = None
    with _Load(settings) as load:
        responder.start()
        proc = ctx.Process(
            target=_controller_process,
            args=(responder.address, settings.model_dump_json(), duration, 50.0, spoof_hz, child),
            name="sim-kuka-bench",
        )
        try:
            proc.start()
            # as the runtime does while juggling: the controller's session first, then armed
            # (no new session, whoever sends)
            deadline = time.monotonic() + 60.0
            while responder.stats.cycles < 10 and time.monotonic() < deadline:
                time.sleep(0.01)
            responder.set_armed(True)
            if flood:
                q = np.zeros(6)
                blob = build_rob(4, np.zeros(6), np.zeros(6), q, q, 0).decode()
                flooder = subprocess.Popen(
                    [sys.executable, "-c", _FLOOD, str(responder.address[1]), blob, str(duration)],
                    stdout=subprocess.PIPE,
                    text=True,
                )
            if not parent.poll(duration + 60.0):
                raise RuntimeError("rsi bench: the controller process did not report")
            report = parent.recv()
        finally:
            if proc.pid is not None:
                proc.join(timeout=10.0)
                if proc.is_alive():
                    proc.terminate()
                    proc.join(timeout=5.0)
            flooded = 0
            if flooder is not None:
                flooded = int(flooder.communicate(timeout=duration + 30.0)[0] or 0)
            responder.stop()
        counts = dict(load.counts)
    st = responder.stats
    ctrl = report["controller"]
    source = tuple(report["source"]) if report["source"] else None
    out = {
        "correction": settings.robot.rsi.correction,
        "cycles": ctrl["cycles"],
        "late_replies": ctrl["delay"],
        "responder_late_replies": st.late_replies,
        "reply_us_p50": st.reply_us_p50,
        "reply_us_p99": st.reply_us_p99,
        "reply_us_p999": st.reply_us_p999,
        "reply_us_max": st.reply_us_max,
        "malformed_sent": report["malformed_sent"],
        "malformed_survived": st.malformed if ctrl["running"] else 0,
        "superseded": st.skipped,
        "foreign_ignored": st.foreign,
        "spoofed": report["spoofed"],
        "spoof_answered": report["spoof_answered"],
        "peer_kept": (
            report["spoof_answered"] == 0
            and st.sessions == 1
            and st.peer == source
            and ctrl["running"]
        ),
        "link_up_at_end": ctrl["running"],
        "stop_reason": ctrl["stop_reason"],
        "controller_overruns": ctrl["overruns"],
        "controller_scheduling": report["scheduling"],
        "responder_scheduling": getattr(responder, "scheduling", None) or "default (thread)",
        "responder_cycles": st.cycles,
        "cycle_ms_measured": st.cycle_ms_measured,
        "load": counts,
    }
    if flood:
        out["flood_sent"] = flooded
    return out


def _startup(
    settings: Settings, priority: int | None, repeats: int, head_start_s: float = 0.0
) -> list[float]:
    """Wall seconds from constructing an ``RsiResponderProcess`` (which starts its
    interpreter) to ``start()`` returning (it serves); with ``head_start_s`` the time of
    ``start()`` alone, that long after the constructor (the runtime's case: it warms its
    kernels in between)."""
    from hardware.rsi import RsiResponderProcess, UdpTransport

    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        responder = RsiResponderProcess(settings, UdpTransport("127.0.0.1", 0), priority)
        if head_start_s:
            time.sleep(head_start_s)
            t0 = time.perf_counter()
        responder.start()
        times.append(time.perf_counter() - t0)
        responder.stop()
    return times


def _startup_figures(settings: Settings, repeats: int) -> dict:
    configured = settings.robot.rsi.realtime_priority
    out = {}
    for label, priority in (("realtime", configured), ("default_priority", None)):
        figures = {}
        for load in ("idle", "loaded"):
            if load == "loaded":
                stack = _Load(settings)
                stack.__enter__()
            try:
                cold = _startup(settings, priority, repeats)
                prepared = _startup(settings, priority, repeats, head_start_s=2.0)
            finally:
                if load == "loaded":
                    stack.__exit__()
            figures[f"{load}_median"] = float(np.median(cold))
            figures[f"{load}_max"] = max(cold)
            figures[f"{load}_prepared_median"] = float(np.median(prepared))
        out[label] = figures
    return out


def run(settings: Settings, quick: bool = False) -> dict:
    duration = 5.0 if quick else 30.0
    rsi = settings.robot.rsi.model_copy(update={"cycle_ms": 4})
    settings = settings.model_copy(update={"robot": settings.robot.model_copy(update={"rsi": rsi})})

    def mode(correction: str) -> Settings:
        r = settings.robot.rsi.model_copy(update={"correction": correction})
        return settings.model_copy(update={"robot": settings.robot.model_copy(update={"rsi": r})})

    chosen = _measure(mode("cartesian"), "process", duration)
    joint = _measure(mode("joint"), "process", duration)
    thread = _measure(mode("cartesian"), "thread", duration)
    flood = _measure(mode("cartesian"), "process", duration / 3, flood=True)
    return {
        "cycle_ms": 4,
        "duration_s": duration,
        "responder": "process",
        **chosen,
        "joint": joint,
        "thread_responder": thread,
        "flood": flood,
        "startup_s": _startup_figures(settings, 3 if quick else 5),
        "load_description": (
            "responder's parent process: 2×640×480 render+blur+threshold+contours at 60 Hz, "
            "filterpy UKF (numba RK4 per sigma point) + find_impacts at 60 Hz, 30 Hz JSON "
            "telemetry to a file; controller in its own process at 4 ms (SCHED_FIFO 20 when "
            "allowed), 50 malformed datagrams/s mixed into its stream, a spoofer sending valid "
            "<Rob> at 83 Hz from another socket of the pinned address; 'joint': the same with "
            "AK corrections; 'thread_responder': the responder as a thread of the loaded "
            "process; 'flood': another process sending valid <Rob> datagrams to the port as "
            "fast as it can for a third of the run"
        ),
        "switch_interval_s": sys.getswitchinterval(),
        "cpus": os.cpu_count(),
    }


def summary(result: dict) -> str:
    j, f, su = result["joint"], result["flood"], result["startup_s"]["realtime"]
    return (
        f"rsi ({result['responder']}): {result['cycles']} cycles at {result['cycle_ms']} ms "
        f"under load, "
        f"{result['late_replies']} late; reply p50 {result['reply_us_p50']:.0f} µs, "
        f"p99 {result['reply_us_p99']:.0f} µs, p99.9 {result['reply_us_p999']:.0f} µs "
        f"(max {result['reply_us_max']:.0f}); {result['malformed_survived']} malformed survived; "
        f"{result['foreign_ignored']} foreign ignored, peer kept: {result['peer_kept']}; "
        f"joint: {j['late_replies']} late, p99.9 {j['reply_us_p999']:.0f} µs, peer kept: "
        f"{j['peer_kept']}; as a thread: {result['thread_responder']['late_replies']} late, "
        f"p99.9 {result['thread_responder']['reply_us_p999']:.0f} µs; flooded "
        f"({f.get('flood_sent', 0)} datagrams): {f['late_replies']} late, p99.9 "
        f"{f['reply_us_p999']:.0f} µs; start-up {su['idle_median']:.2f} s idle, "
        f"{su['loaded_median']:.2f} s loaded"
    )
