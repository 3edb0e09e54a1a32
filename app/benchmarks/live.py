"""``juggler bench --section live``: the live rig (``juggler serve`` as a separate process, the
simulated rig juggling with auto-throw) for a fixed time, first alone, then under the load of
people watching and scripting it: a headless browser on the dashboard and its 3D view (when
Chromium and Playwright are installed), WebSocket clients on the telemetry and the 3D view,
HTTP requests at a set rate (reads, and writes the server must refuse) and one anonymous 100 MB
request. The figures come from the server's own ``GET /api/metrics``.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import tomli_w

from core.settings import Settings

TOKEN = "bench-live-token-0123456789abcdef"
HTTP_RATE_HZ = 100.0
BIG_REQUEST_BYTES = 100 * 1024 * 1024
WARM_UP_S = 8.0


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _settings_file(settings: Settings, folder: Path) -> Path:
    tree = settings.model_dump(mode="json", exclude={"server": {"token"}})

    def drop_none(node: Any) -> Any:
        if isinstance(node, dict):
            return {k: drop_none(v) for k, v in node.items() if v is not None}
        if isinstance(node, list):
            return [drop_none(v) for v in node]
        return node

    path = folder / "bench.toml"
    path.write_text(tomli_w.dumps(drop_none(tree)), encoding="utf-8")
    return path


class _Serve:
    """``juggler serve`` on free ports, the simulated rig throwing by itself."""

    def __init__(self, settings: Settings, folder: Path) -> None:
        self.port, self.viser_port = _free_port(), _free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        config = _settings_file(settings, folder)
        self.log = (folder / "serve.log").open("w")
        self.proc = subprocess.Popen(
            [
                sys.executable, "-m", "app.cli", "serve", "--config", str(config),
                "--port", str(self.port), "--viser-port", str(self.viser_port),
                "--set", "robot.rsi.listen_port=0",
                "--set", "sim.auto_throw=true",
                "--set", "sim.throw_interval_s=2.0",
                "--set", f"recordings.dir={folder / 'recordings'}",
            ],
            stdout=self.log,
            stderr=subprocess.STDOUT,
            env=os.environ | {"JUGGLER_TOKEN": TOKEN},
        )  # fmt: skip

    def wait_up(self, client, timeout_s: float = 120.0) -> None:
        import httpx

        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"juggler serve exited ({self.proc.returncode})")
            try:
                state = client.get(f"{self.base}/api/state", timeout=2.0).json()
                if not state["arm_blockers"]:
                    return
            except (httpx.HTTPError, ValueError, KeyError):  # not up (or not answering) yet
                pass
            time.sleep(0.2)
        raise RuntimeError("juggler serve did not become ready")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self.log.close()


async def _http_load(base: str, rate_hz: float, stop: threading.Event, out: dict) -> None:
    import httpx

    reads = ["/api/state", "/api/params", "/api/recordings", "/api/health", "/api/throws"]
    bad = {"Authorization": "Bearer wrong-token-0123456789"}
    writes = [
        ("POST", "/api/arm", None),
        ("PUT", "/api/params", bad),
        ("POST", "/api/sim/throw", bad),
        ("POST", "/api/disarm", None),
    ]
    async with httpx.AsyncClient(base_url=base, timeout=5.0) as client:
        k = 0
        t_next = time.monotonic()
        pending: set[asyncio.Task] = set()

        async def one(i: int) -> None:
            try:
                if i % 4 == 3:
                    method, path, headers = writes[(i // 4) % len(writes)]
                    r = await client.request(method, path, headers=headers, json={})
                    out["refused" if r.status_code in (401, 403) else "accepted_writes"] += 1
                else:
                    r = await client.get(reads[i % len(reads)])
                    out["reads"] += 1
                out["errors_5xx"] += r.status_code >= 500
            except httpx.HTTPError:
                out["failed"] += 1

        while not stop.is_set():
            t_next += 1.0 / rate_hz
            task = asyncio.create_task(one(k))
            out["sent"] += 1
            pending.add(task)
            task.add_done_callback(pending.discard)
            k += 1
            await asyncio.sleep(max(0.0, t_next - time.monotonic()))
        await asyncio.gather(*pending, return_exceptions=True)


async def _big_request(base: str, out: dict) -> None:
    import httpx

    chunk = b"\0" * (1 << 20)

    async def body():
        for _ in range(BIG_REQUEST_BYTES // len(chunk)):
            yield chunk

    t0 = time.monotonic()
    async with httpx.AsyncClient(base_url=base, timeout=60.0) as client:
        try:
            r = await client.post(
                "/api/sim/throw", content=body(), headers={"Content-Type": "application/json"}
            )
            out["big_request_status"] = r.status_code
        except httpx.HTTPError as exc:  # the server may close the connection early: fine
            out["big_request_status"] = f"closed ({type(exc).__name__})"
    out["big_request_s"] = time.monotonic() - t0


async def _ws_reader(
    url: str, subprotocols: list[str] | None, stop: threading.Event, out: dict
) -> None:
    import websockets
    from websockets.exceptions import WebSocketException

    try:
        async with websockets.connect(url, subprotocols=subprotocols, max_size=None) as ws:
            while not stop.is_set():
                try:
                    await asyncio.wait_for(ws.recv(), timeout=0.5)
                    out["ws_messages"] += 1
                except TimeoutError:
                    continue
    except (OSError, WebSocketException) as exc:  # refused, dropped:
        # part of the result
        out.setdefault("ws_errors", []).append(f"{url.split('?')[0]}: {type(exc).__name__}")


def _browser(base: str, stop: threading.Event, out: dict) -> None:
    """The operator's dashboard with its 3D view, drawn by headless Chromium (software GL)."""
    exe = shutil.which("chromium")
    try:
        from playwright.sync_api import Error as PlaywrightError
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        out["browser"] = "playwright not installed"
        return
    if exe is None:
        out["browser"] = "chromium not installed"
        return
    args = [
        "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync",
    ]  # fmt: skip
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, headless=True, args=args)
        page = browser.new_page(viewport={"width": 1600, "height": 1000})
        page.goto(f"{base}/")
        try:
            page.fill("#login-token", TOKEN, timeout=5000)
            page.click("#login-submit", timeout=5000)
        except PlaywrightError:  # an older page without the login dialog: watch it anyway
            pass
        out["browser"] = "chromium"
        while not stop.wait(0.5):
            pass
        browser.close()


def _phase(settings: Settings, duration_s: float, loaded: bool, folder: Path) -> dict[str, Any]:
    import httpx

    serve = _Serve(settings, folder)
    load: dict[str, Any] = {
        "sent": 0, "reads": 0, "refused": 0, "accepted_writes": 0, "failed": 0,
        "errors_5xx": 0, "ws_messages": 0,
    }  # fmt: skip
    stop = threading.Event()
    threads: list[threading.Thread] = []
    try:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        with httpx.Client(timeout=10.0) as client:
            serve.wait_up(client)
            client.post(f"{serve.base}/api/arm", headers=auth).raise_for_status()
            time.sleep(WARM_UP_S)
            client.post(f"{serve.base}/api/metrics/reset", headers=auth).raise_for_status()
            before = client.get(f"{serve.base}/api/metrics").json()["rsi"]
            if loaded:
                ws = f"ws://127.0.0.1:{serve.port}/ws/telemetry?token={TOKEN}"
                import viser

                viser_ws = f"ws://127.0.0.1:{serve.viser_port}/"

                async def clients() -> None:
                    await asyncio.gather(
                        _http_load(serve.base, HTTP_RATE_HZ, stop, load),
                        _ws_reader(ws, None, stop, load),
                        _ws_reader(ws, None, stop, load),
                        _ws_reader(viser_ws, [f"viser-v{viser.__version__}"], stop, load),
                        _ws_reader(viser_ws, [f"viser-v{viser.__version__}"], stop, load),
                        _big_request(serve.base, load),
                    )

                threads = [
                    threading.Thread(target=lambda: asyncio.run(clients()), name="bench-load"),
                    threading.Thread(
                        target=_browser, args=(serve.base, stop, load), name="bench-browser"
                    ),
                ]
                for th in threads:
                    th.start()
            t_load = time.monotonic()
            time.sleep(duration_s)
            stop.set()
            for th in threads:
                th.join(timeout=60)
            m = client.get(f"{serve.base}/api/metrics").json()
            if loaded:  # what the server really answered: the set rate is only what was sent
                answered = sum(load[k] for k in ("reads", "refused", "accepted_writes"))
                load["http_answered_per_s"] = round(answered / (time.monotonic() - t_load), 1)
    finally:
        stop.set()
        serve.stop()
    rsi = m["rsi"]
    return {
        "duration_s": round(m["duration_s"], 1),
        "rsi_cycle_ms": rsi["cycle_ms"],
        "rsi_responder": rsi["responder"],
        "rsi_cycles": rsi["cycles"] - before["cycles"],
        "rsi_late": rsi["late"] - before["late"],
        "rsi_reply_us_p99": rsi["reply_us_p99"],
        "rsi_reply_us_p999": rsi["reply_us_p999"],
        "loop_latency_us_p50": m["loop_latency_us"]["p50"],
        "loop_latency_us_p99": m["loop_latency_us"]["p99"],
        "frame_age_ms_p99": m["frame_age_ms"]["p99"],
        "watchdog_trips": m["watchdog_trips"],
        "faults": m["faults"],
        "bounces": m["throws"]["bounces"],
        "balls_lost": m["throws"]["lost"],
        "throws": m["throws"]["total"],
        # why each ball that was not juggled on ended: a loss is read, not only counted (the
        # throws of the measurement, as "balls_lost": /api/throws lists older ones too)
        "ended": m["throws"]["ended"],
        **({"load": load} if loaded else {}),
    }


def run(settings: Settings, quick: bool = False) -> dict[str, Any]:
    duration = 30.0 if quick else 120.0
    with tempfile.TemporaryDirectory(prefix="juggler-bench-live-") as tmp:
        folder = Path(tmp)
        unloaded = _phase(settings, duration, False, folder)
        loaded = _phase(settings, duration, True, folder)
    loaded["unloaded"] = unloaded
    loaded["ratio_loop_latency_p99"] = loaded["loop_latency_us_p99"] / max(
        unloaded["loop_latency_us_p99"], 1e-9
    )
    return loaded


def summary(r: dict[str, Any]) -> str:
    u = r["unloaded"]
    return (
        f"live {r['duration_s']:.0f} s at {r['rsi_cycle_ms']} ms ({r['rsi_responder']}): "
        f"RSI late {r['rsi_late']} of {r['rsi_cycles']} (p99 {r['rsi_reply_us_p99']:.0f} µs), "
        f"loop p50/p99 {r['loop_latency_us_p50']:.0f}/{r['loop_latency_us_p99']:.0f} µs, "
        f"frame age p99 {r['frame_age_ms_p99']:.1f} ms, watchdog trips {r['watchdog_trips']}, "
        f"bounces {r['bounces']}, lost {r['balls_lost']}, HTTP sent {r['load']['sent']} "
        f"answered {r['load']['http_answered_per_s']}/s | unloaded: late {u['rsi_late']}, "
        f"loop p99 {u['loop_latency_us_p99']:.0f} µs, lost {u['balls_lost']}"
    )
