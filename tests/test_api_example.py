"""examples/01_scripted_throws.py against a live server: it logs in, sets parameters, arms,
throws, follows the throw and summarises; a bad parameter stops it with the field named; it
needs nothing beyond the standard library (``make run`` installs no HTTP client)."""

import importlib.util
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import uvicorn

from app.auth import ApiToken
from app.runtime import Runtime
from app.server import create_app
from core.settings import Settings

from .conftest import free_port

TOKEN = ApiToken("example-test-token-0123456789", "settings")
EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "01_scripted_throws.py"


def _example():
    spec = importlib.util.spec_from_file_location("scripted_throws", EXAMPLE)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def url(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("example")
    port = free_port()
    s = Settings()
    s = s.model_copy(
        update={
            "server": s.server.model_copy(update={"port": port}),
            "robot": s.robot.model_copy(
                update={"rsi": s.robot.rsi.model_copy(update={"listen_port": 0})}
            ),
            "recordings": s.recordings.model_copy(update={"dir": tmp / "recordings"}),
            "sim": s.sim.model_copy(update={"auto_throw": False}),
            # a shared 2-core machine: tolerate scheduling hiccups (the default is 0.25 s)
            "safety": s.safety.model_copy(update={"watchdog_s": 1.0}),
        }
    )
    runtime = Runtime(s)
    srv = uvicorn.Server(
        uvicorn.Config(
            create_app(runtime, token=TOKEN, scene=False),
            host="127.0.0.1",
            port=port,
            log_level="warning",
        )
    )
    th = threading.Thread(target=srv.run)
    th.start()
    deadline = time.monotonic() + 30
    while not srv.started and time.monotonic() < deadline:
        time.sleep(0.05)
    yield f"http://127.0.0.1:{port}", runtime
    srv.should_exit = True
    th.join(timeout=30)


def test_scripted_throws_run_and_summarise(url, tmp_path, capsys):
    base, runtime = url
    throws = tmp_path / "throws.json"
    throws.write_text(json.dumps([{"position": [3.0, 0.0, 1.4], "velocity": [-4.2, 0.0, 2.4]}]))
    out = tmp_path / "results.json"
    argv = [
        "--url",
        base,
        "--token",
        TOKEN.value,
        "--throws-file",
        str(throws),
        "--set",
        "pid_kp=0.7",
        "--timeout",
        "3",
        "--json",
        str(out),
    ]
    assert _example().main(argv) == 0
    text = capsys.readouterr().out
    assert "pid_kp=0.7" in text and "summary: 1 throws" in text
    result = json.loads(out.read_text())
    (one,) = result["throws"]
    assert one["release"]["position"] == [3.0, 0.0, 1.4] and one["bounces"] >= 0
    assert runtime.params.pid_kp == 0.7
    assert runtime.state().mode.value == "disarmed"


def test_a_bad_parameter_stops_the_script_naming_the_field(url):
    base, runtime = url
    before = runtime.params
    with pytest.raises(SystemExit, match="pid_kp"):
        _example().main(["--url", base, "--token", TOKEN.value, "--set", "pid_kp=99"])
    with pytest.raises(SystemExit, match="unknown parameter"):
        _example().main(["--url", base, "--token", TOKEN.value, "--set", "gain=1"])
    assert runtime.params == before


def test_a_wrong_token_stops_the_script(url):
    base, _ = url
    with pytest.raises(SystemExit, match="login: HTTP 401"):
        _example().main(["--url", base, "--token", "wrong-token-0123456789"])


def test_the_example_needs_only_the_standard_library():
    # -S: no site-packages at all; -I: no user site, no PYTHONPATH, no script folder tricks
    r = subprocess.run(
        [sys.executable, "-I", "-S", str(EXAMPLE), "--help"], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert "--throws" in r.stdout
