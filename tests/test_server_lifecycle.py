"""The whole server (uvicorn + runtime + 3D view + telemetry) starts, serves and leaves nothing behind."""

import os
import signal
import subprocess
import sys
import threading
import time

import httpx
import uvicorn
from websockets.sync.client import connect

from app.auth import ApiToken
from app.runtime import Runtime
from app.server import create_app
from core.settings import Settings

from .conftest import free_port, port_is_free

TOKEN = ApiToken("lifecycle-test-token-0123", "settings")


def _settings(port: int, viser_port: int, tmp_path) -> Settings:
    s = Settings()
    return s.model_copy(
        update={
            "server": s.server.model_copy(update={"port": port, "viser_port": viser_port}),
            "robot": s.robot.model_copy(
                update={"rsi": s.robot.rsi.model_copy(update={"listen_port": 0})}
            ),
            "recordings": s.recordings.model_copy(update={"dir": tmp_path / "recordings"}),
            "sim": s.sim.model_copy(update={"throw_interval_s": 1.0, "auto_throw": True}),
        }
    )


def test_server_starts_serves_and_stops_cleanly(tmp_path):
    port, vport = free_port(), free_port()
    before = {t.ident for t in threading.enumerate()}
    runtime = Runtime(_settings(port, vport, tmp_path))
    app = create_app(runtime, token=TOKEN)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning"))
    th = threading.Thread(target=server.run)
    th.start()
    try:
        deadline = time.monotonic() + 20
        while not server.started and time.monotonic() < deadline:
            time.sleep(0.05)
        assert server.started
        base = f"http://127.0.0.1:{port}"
        r = httpx.get(f"{base}/api/health", timeout=5)
        assert r.status_code == 200 and r.json()["status"] == "ok"
        assert r.json()["viser_port"] == vport
        assert "juggler" in httpx.get(f"{base}/", timeout=5).text
        assert httpx.get(f"http://127.0.0.1:{vport}/", timeout=5).status_code == 200
        # the world throws a ball and it flies (auto-throw after 0.5 s)
        deadline = time.monotonic() + 5
        while runtime.state().ball_truth is None and time.monotonic() < deadline:
            time.sleep(0.05)
        z0 = runtime.state().ball_truth[2]
        time.sleep(0.1)
        z1 = runtime.state().ball_truth
        assert z1 is None or z1[2] != z0
        # a telemetry client left connected must not keep the server alive
        ws = connect(f"ws://127.0.0.1:{port}/ws/telemetry?token={TOKEN.value}", open_timeout=5)
        assert '"mode"' in ws.recv(timeout=5)
        # the scene thread really draws
        assert app.state.scene.frames_drawn > 0
    finally:
        server.should_exit = True
        th.join(timeout=20)
    ws.close()
    assert not th.is_alive()
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline and not (port_is_free(port) and port_is_free(vport)):
        time.sleep(0.05)
    assert port_is_free(port) and port_is_free(vport)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        leftover = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
        if not leftover:
            break
        time.sleep(0.05)
    assert not leftover, leftover


def _serve(tmp_path, port: int, vport: int) -> subprocess.Popen:
    env = {k: v for k, v in os.environ.items() if not k.startswith("JUGGLER_")}
    env["HOME"] = str(tmp_path)
    cmd = [
        sys.executable,
        "-m",
        "app.cli",
        "serve",
        "--port",
        str(port),
        "--viser-port",
        str(vport),
        "--set",
        f"recordings.dir={tmp_path / 'recordings'}",
        "--set",
        "robot.rsi.listen_port=0",
    ]
    return subprocess.Popen(
        cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )


def _until_started(proc: subprocess.Popen) -> list[str]:
    lines = []
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        if "dashboard at" in line:
            return lines
    raise AssertionError("serve did not start:\n" + "".join(lines))


def test_serve_prints_a_new_token_once_and_stops_on_sigterm(tmp_path):
    port, vport = free_port(), free_port()
    proc = _serve(tmp_path, port, vport)
    try:
        out = "".join(_until_started(proc))
        token_file = tmp_path / ".config" / "juggler" / "token"
        token = token_file.read_text().strip()
        assert f"new API token {token}" in out
        assert oct(token_file.stat().st_mode & 0o777) == "0o600"
        auth = {"Authorization": f"Bearer {token}"}
        r = httpx.post(f"http://127.0.0.1:{port}/api/arm", headers=auth, timeout=5)
        assert r.status_code == 200
        # a ball in the run (a run with no throw and no measurement is not kept)
        r = httpx.post(f"http://127.0.0.1:{port}/api/sim/throw", headers=auth, timeout=5)
        assert r.status_code in (200, 409)  # 409: the automatic throw's ball is in play
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline:
            if httpx.get(f"http://127.0.0.1:{port}/api/state", timeout=5).json()["ball"]:
                break
            time.sleep(0.05)
    finally:
        proc.send_signal(signal.SIGTERM)
        # uvicorn shuts down gracefully, then re-raises the signal it caught
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM)
    assert "Traceback" not in proc.stdout.read()
    # the armed run was recorded and the recorder finished the file on the way down
    assert [p.suffix for p in (tmp_path / "recordings").iterdir()] == [".mcap"]
    assert port_is_free(port) and port_is_free(vport)
    # the second start reads the stored token and does not print it again
    proc = _serve(tmp_path, port, vport)
    try:
        out = "".join(_until_started(proc))
        assert "API token from" in out and token not in out
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) in (0, -signal.SIGTERM)
