"""The real-rig runtime against the digital twin, both as separate processes: ``juggler twin``
(a KUKA controller over RSI/UDP and two MJPEG cameras) and ``juggler serve --config`` with the
file the twin wrote. The runtime knows the robot only from its datagrams and the ball only from
the cameras; what really happened comes from the twin's report. Then the devices fail: the
cameras unplugged and the RSI cable pulled while armed give FAULT with the reason, and a reset
(plus the operator's moves) brings the rig back."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.conftest import free_port, port_is_free

TOKEN = "twin-test-token-0123456789"
AUTH = {"Authorization": f"Bearer {TOKEN}"}


def _wait(pred, timeout: float, step: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = pred()
        if value:
            return value
        time.sleep(step)
    return pred()


def _juggler(*args: str, log: Path) -> subprocess.Popen:
    env = os.environ | {"JUGGLER_TOKEN": TOKEN, "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(
        [sys.executable, "-m", "app.cli", *args],
        stdout=log.open("w"),
        stderr=subprocess.STDOUT,
        env=env,
    )


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


@pytest.fixture(scope="module")
def rig(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("twin")
    config, report = tmp / "twin.toml", tmp / "report.json"
    camera_port = free_port()
    twin = _juggler(
        "twin",
        "--write-config", str(config),
        "--throws", "0",  # the tests throw (POST /twin/throw) once the runtime is armed
        "--bounces", "3",
        "--keep-running",
        "--camera-port", str(camera_port),
        "--report", str(report),
        log=tmp / "twin.log",
    )  # fmt: skip
    serve = None
    try:
        assert _wait(config.exists, 60), (tmp / "twin.log").read_text()
        port, vport = free_port(), free_port()
        serve = _juggler(
            "serve",
            "--config", str(config),
            "--port", str(port),
            "--viser-port", str(vport),
            # a shared 2-core CI machine: tolerate scheduling hiccups of a second
            "--set", "safety.watchdog_s=1.0",
            "--set", f"recordings.dir={tmp / 'recordings'}",
            log=tmp / "serve.log",
        )  # fmt: skip
        base = f"http://127.0.0.1:{port}"

        def up():
            try:
                return httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200
            except httpx.HTTPError:
                return False

        assert _wait(up, 90), (tmp / "serve.log").read_text()
        yield {
            "base": base,
            "twin": f"http://127.0.0.1:{camera_port}",
            "config": config,
            "report": report,
            "tmp": tmp,
            "serve_proc": serve,
            "twin_proc": twin,
            "ports": (port, vport),
        }
    finally:
        # uvicorn re-raises the SIGTERM it handled once it has shut down in order
        codes = (_stop(serve) if serve is not None else 0, _stop(twin))
        assert codes[0] in (0, -signal.SIGTERM) and codes[1] == 0, codes


def _state(rig) -> dict:
    return httpx.get(f"{rig['base']}/api/state", timeout=5.0).json()


def _ready(rig, timeout: float = 60.0) -> dict:
    """Until arming is allowed; a racket away from home is brought home as an operator would."""

    def check():
        s = _state(rig)
        if s["mode"] in ("fault", "e-stopped"):
            httpx.post(f"{rig['base']}/api/reset", headers=AUTH, timeout=5.0)
        elif s["mode"] not in ("disarmed", "commissioning"):  # armed: a test before this one
            httpx.post(f"{rig['base']}/api/disarm", headers=AUTH, timeout=10.0)
        elif s["mode"] == "disarmed" and any("from home" in b for b in s["arm_blockers"]):
            httpx.post(f"{rig['base']}/api/home", headers=AUTH, timeout=5.0)
        return s if not s["arm_blockers"] and s["mode"] == "disarmed" else None

    s = _wait(check, timeout, step=0.25)
    assert s, _state(rig)
    return s


def test_the_written_settings_name_the_real_rig(rig):
    tree = tomllib.loads(rig["config"].read_text())
    assert tree["robot"]["controller"] == "kuka"
    assert tree["camera_rig"]["source"] == "opencv"
    assert all(d.startswith("http://127.0.0.1:") for d in tree["camera_rig"]["devices"])


def test_serve_runs_the_real_rig_from_the_robots_own_datagrams(rig):
    health = httpx.get(f"{rig['base']}/api/health").json()
    assert health["rig"] == "real" and health["simulated"] is False
    s = _ready(rig)
    assert s["rig"] == "real" and s["rsi"]["connected"] and s["cameras"]["source"] == "opencv"
    assert s["ball_truth"] is None  # the runtime never sees the twin's state
    home = tomllib.loads(rig["config"].read_text())["work_zone"]["home_m"]
    np.testing.assert_allclose(s["robot_pose"][:3], home, atol=0.03)  # from RIst
    pose = np.array(s["racket_pose"]).reshape(4, 4)
    np.testing.assert_allclose(pose[:3, 3], s["robot_pose"][:3])
    assert len(s["joints"]) == 6 and s["rsi"]["listening"].startswith("127.0.0.1:")
    r = httpx.post(f"{rig['base']}/api/sim/throw", headers=AUTH)
    assert r.status_code == 409 and "real robot" in r.json()["detail"]
    r = httpx.post(f"{rig['base']}/api/sim/fault", json={"spec": "desync"}, headers=AUTH)
    assert r.status_code == 409


def test_the_twin_throws_and_the_runtime_catches(rig):
    _ready(rig)
    assert httpx.post(f"{rig['base']}/api/arm", headers=AUTH).status_code == 200

    def results() -> list:
        return httpx.get(f"{rig['twin']}/twin/status", timeout=5.0).json()["results"]

    accepted = 0
    for _ in (1, 2):  # two throws, each once the last is over (caught by hand or fell)
        r = httpx.post(f"{rig['twin']}/twin/throw", timeout=5.0)
        assert r.status_code == 200, r.text
        accepted += 1
        second = httpx.post(f"{rig['twin']}/twin/throw", timeout=5.0)
        if second.status_code == 200:
            # handled only after that ball was over (a short flight on a busy machine): a
            # throw like any other, never one beside a ball in play
            assert len(results()) >= accepted, results()
            accepted += 1
        else:
            assert second.status_code == 409, second.text
        assert _wait(lambda n=accepted: len(results()) >= n, 30, step=0.25), results()
    rig["throws"] = accepted  # what the twin's report must count
    status = httpx.get(f"{rig['twin']}/twin/status", timeout=5.0).json()
    assert status, httpx.get(f"{rig['twin']}/twin/status").json()
    # the twin counts: at least one of the two throws caught (the first catch of a throw, the
    # paper's point). How long it then juggles depends on how busy the machine is: measured
    # with `juggler twin --report`, not asserted here
    caught = [r for r in status["results"] if r["caught"] and r["bounces"] >= 1]
    assert caught, status["results"]
    throws = httpx.get(f"{rig['base']}/api/throws", headers=AUTH, timeout=5.0).json()
    assert any(t["caught"] for t in throws), throws  # and the runtime knows it caught one
    s = _state(rig)
    assert s["mode"] in ("waiting", "lost", "juggling", "tracking"), s["mode_reason"]
    assert s["rsi"]["late_replies"] < s["rsi"]["cycles"] * 0.05


def test_unplugged_cameras_fault_and_a_reset_recovers(rig):
    _ready(rig)
    assert httpx.post(f"{rig['base']}/api/arm", headers=AUTH).status_code == 200
    httpx.post(f"{rig['twin']}/twin/cameras", json={"on": False})
    s = _wait(lambda: (st := _state(rig))["mode"] == "fault" and st, 20)
    assert s and "camera silent" in s["mode_reason"], _state(rig)
    assert _wait(lambda: _state(rig)["cameras"]["problem"], 10)
    r = httpx.post(f"{rig['base']}/api/arm", headers=AUTH)
    assert r.status_code == 409 and "reset" in r.json()["detail"]
    httpx.post(f"{rig['twin']}/twin/cameras", json={"on": True})
    _ready(rig)  # reset, the cameras back: ready to arm again
    assert _wait(lambda: _state(rig)["cameras"]["problem"] is None, 20)


def test_a_pulled_rsi_cable_faults_and_a_reset_recovers(rig):
    _ready(rig)
    assert httpx.post(f"{rig['base']}/api/arm", headers=AUTH).status_code == 200
    httpx.post(f"{rig['twin']}/twin/rsi", json={"on": False})
    s = _wait(lambda: (st := _state(rig))["mode"] == "fault" and st, 20)
    assert s and "robot silent" in s["mode_reason"], _state(rig)
    time.sleep(1.0)
    httpx.post(f"{rig['twin']}/twin/rsi", json={"on": True})
    s = _ready(rig)  # the operator restarted RSI on the twin; reset and home here
    assert s["rsi"]["connected"]


def test_the_twin_reports_what_happened(rig):
    _stop(rig["twin_proc"])
    report = json.loads(rig["report"].read_text())
    assert report["throws"] == rig.get("throws", 2) and report["caught"] >= 1
    assert report["rsi"]["cycles"] > 0 and report["link_up_s"] is not None
    # the only stop was the pulled cable's RSITimeout
    assert report["rsi"]["stops"] >= 1 and "RSITimeout" in report["rsi"]["stop_reasons"][-1]
    assert _stop(rig["serve_proc"]) in (0, -signal.SIGTERM)
    assert all(port_is_free(p) for p in rig["ports"])
