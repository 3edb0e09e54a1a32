"""The API's boundary (issue 14): Host and Origin (item 2), the token before the body and
bounded bodies (item 3, at the ASGI level; the live loop under a 256 MB attack is in
``test_security_load``), the tokenless e-stop only as JSON (item 4), bounded and finite values
on every parameter route (item 6), and how the token gets in (item 8).

One app on the simulated rig (3D view on, so the page's ``frame-src`` is real) serves the module;
the test client talks to it as ``http://127.0.0.1:8000``.
"""

import asyncio
import json
import math

import pytest
from fastapi.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from app.auth import ApiToken
from app.cli import main
from app.runtime import Runtime
from app.server import create_app
from core.settings import Settings

from .conftest import free_port, make_ready

TOKEN = ApiToken("security-test-token-0123456789", "settings")
AUTH = {"Authorization": f"Bearer {TOKEN.value}"}
BASE = "http://127.0.0.1:8000"
EVIL = "http://evil.example"


def _settings(tmp_path, **server) -> Settings:
    s = Settings()
    return s.model_copy(
        update={
            "server": s.server.model_copy(
                update={
                    "viser_port": free_port(),
                    "calibration_dir": tmp_path / "calibration",
                    **server,
                }
            ),
            "robot": s.robot.model_copy(
                update={"rsi": s.robot.rsi.model_copy(update={"listen_port": 0})}
            ),
            "recordings": s.recordings.model_copy(update={"dir": tmp_path / "recordings"}),
            "sim": s.sim.model_copy(update={"auto_throw": False}),
        }
    )


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    settings = _settings(tmp_path_factory.mktemp("security"))
    runtime = Runtime(settings)
    with TestClient(create_app(runtime, token=TOKEN), base_url=BASE) as c:
        c.runtime = runtime
        yield c


def _mode(client) -> str:
    return client.get("/api/state").json()["mode"]


@pytest.fixture
def disarmed(client):
    """Each test starts disarmed and ready to arm (and leaves the rig disarmed)."""
    make_ready(client.runtime)
    yield client
    if _mode(client) in ("e-stopped", "fault"):
        client.post("/api/reset", headers=AUTH)
    if _mode(client) != "disarmed":
        client.post("/api/disarm", headers=AUTH)


# -- item 2: Host and Origin ------------------------------------------------------------------

PAGES = [
    "/api/state",
    "/api/params",
    "/api/recordings",
    "/api/calibration",
    "/",
    "/api/health",
    "/openapi.json",
    "/static/app.js",
]


@pytest.mark.parametrize("path", PAGES)
def test_a_rebound_host_name_reads_nothing(client, path):
    for host in (
        "evil.example",
        "evil.example:8000",
        "127.0.0.1.evil.example:8000",
        "localhost.evil.example",
        "[::2]:8000",
        "",
        "127.0.0.1:8000:1",
    ):
        r = client.get(path, headers={"Host": host})
        assert r.status_code == 400, (host, r.status_code)
        assert "Host" in r.json()["detail"]
    for host in ("127.0.0.1:8000", "localhost:8000", "[::1]:8000", "LOCALHOST", "localhost."):
        assert client.get(path, headers={"Host": host}).status_code == 200, host


def test_a_foreign_origin_cannot_command_or_read(disarmed):
    client = disarmed
    for origin in (
        EVIL,
        "http://evil.example:8000",
        "null",
        "http://127.0.0.1:3000",
        "http://localhost:8080",
        "https://127.0.0.1:8000",
        "file://",
    ):
        headers = AUTH | {"Origin": origin}  # even a page that somehow had the token
        assert client.post("/api/arm", headers=headers).status_code == 403, origin
        assert client.get("/api/state", headers={"Origin": origin}).status_code == 403, origin
    assert _mode(client) == "disarmed"
    # the dashboard itself (same origin, under any of our names) works
    for origin in (BASE, "http://localhost:8000", "http://[::1]:8000"):
        make_ready(client.runtime)  # the racket home again after the last arm
        r = client.post("/api/arm", headers=AUTH | {"Origin": origin})
        assert r.status_code == 200, (origin, r.text)
        client.post("/api/disarm", headers=AUTH)


def test_the_telemetry_websocket_refuses_a_foreign_origin(client):
    url = f"ws://127.0.0.1:8000/ws/telemetry?token={TOKEN.value}"
    for origin in (EVIL, "http://127.0.0.1:3000", "null"):
        with (
            pytest.raises(WebSocketDisconnect),
            client.websocket_connect(url, headers={"Origin": origin}) as ws,
        ):
            ws.receive_text()
    with client.websocket_connect(url, headers={"Origin": BASE}) as ws:
        assert '"seq"' in ws.receive_text()
    with (
        pytest.raises(WebSocketDisconnect),
        client.websocket_connect(url.replace("127.0.0.1", "evil.example")) as ws,
    ):
        ws.receive_text()


def test_the_pages_frame_src_comes_from_the_settings_not_the_request(client):
    vport = client.get("/api/health").json()["viser_port"]
    policies = {
        client.get("/", headers={"Host": h}).headers["content-security-policy"]
        for h in ("127.0.0.1:8000", "localhost:8000", "[::1]:8000")
    }
    assert len(policies) == 1  # the same policy whatever name the request used
    (frame,) = [p.strip() for p in policies.pop().split(";") if p.strip().startswith("frame-src")]
    # (CSP cannot name an IPv6 literal: [::1] is not among the sources)
    assert frame.split()[1:] == [f"http://127.0.0.1:{vport}", f"http://localhost:{vport}"]


def test_host_policy_by_bind():
    from app.guard import HostPolicy

    def names(host, allowed=()):
        s = Settings().server.model_copy(update={"host": host, "allowed_hosts": allowed})
        return HostPolicy.from_settings(s).names

    assert names("127.0.0.1") == {"127.0.0.1", "localhost", "::1"}
    assert names("::1", ("robot-pc.lab",)) == {"127.0.0.1", "localhost", "::1", "robot-pc.lab"}
    assert names("192.168.1.20") == {"192.168.1.20"}  # the bound address only
    assert names("192.168.1.20", ("Robot-PC.lab.",)) == {"192.168.1.20", "robot-pc.lab"}
    assert names("0.0.0.0", ("robot-pc",)) == {"127.0.0.1", "localhost", "::1", "robot-pc"}
    policy = HostPolicy(frozenset({"robot-pc"}))
    assert policy.host_allowed(["robot-pc:8000"]) and not policy.host_allowed(["robot-pc", "x"])
    ok = policy.origin_allowed
    assert ok([], "http", 8000) and ok(["http://robot-pc:8000"], "http", 8000)
    assert ok(["https://robot-pc"], "https", 443)
    assert not ok(["https://robot-pc:8000"], "http", 8000)  # another scheme, another origin
    assert not ok(["http://robot-pc:8000/path"], "http", 8000)
    assert not ok(["http://user@robot-pc:8000"], "http", 8000)
    assert not ok(["http://robot-pc"], "http", 8000)  # port 80 is not ours


# -- item 3: the token before the body, bodies bounded (ASGI level) ----------------------------


def _asgi(app, method, path, headers, chunks):
    """Call the app as a server would; returns (status, body chunks the app pulled)."""
    pulled = []
    feed = list(chunks)
    sent = []

    async def receive():
        if not feed:
            return {"type": "http.disconnect"}
        chunk = feed.pop(0)
        pulled.append(chunk)
        return {"type": "http.request", "body": chunk, "more_body": bool(feed)}

    async def send(message):
        sent.append(message)

    scope = {
        "type": "http",
        "asgi": {"version": "3.0"},
        "http_version": "1.1",
        "method": method,
        "scheme": "http",
        "path": path,
        "raw_path": path.encode(),
        "query_string": b"",
        "root_path": "",
        "client": ("127.0.0.1", 50000),
        "server": ("127.0.0.1", 8000),
        "headers": [(k.lower().encode(), v.encode()) for k, v in headers.items()],
    }
    asyncio.run(app(scope, receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    return start["status"], pulled


def test_no_byte_of_the_body_is_read_without_the_token(client):
    app = client.app
    host = {"Host": "127.0.0.1:8000", "Content-Type": "application/json"}
    body = [b"[" + b"1," * 500_000] * 4
    for path in ("/api/sim/throw", "/api/arm", "/api/params", "/api/calibration/images"):
        for extra in ({"Content-Length": str(256 * 2**20)}, {"Transfer-Encoding": "chunked"}):
            status, pulled = _asgi(
                app, "POST" if path != "/api/params" else "PUT", path, host | extra, body
            )
            assert status == 401 and pulled == [], (path, extra)


def test_a_declared_length_over_the_routes_limit_is_refused_unread(client):
    app = client.app
    s = client.runtime.settings.server
    h = {"Host": "127.0.0.1:8000", "Content-Type": "application/json"} | AUTH
    status, pulled = _asgi(
        app, "PUT", "/api/params", h | {"Content-Length": str(s.max_body_bytes + 1)}, [b"{}"]
    )
    assert status == 413 and pulled == []
    # the upload route has its own, larger limit (documented as x-max-body-bytes)
    upload = client.get("/openapi.json").json()["paths"]["/api/calibration/images"]["post"]
    limit = upload["x-max-body-bytes"]
    assert limit > s.max_upload_bytes > s.max_body_bytes
    status, pulled = _asgi(
        app, "POST", "/api/calibration/images", h | {"Content-Length": str(limit + 1)}, [b"x"]
    )
    assert status == 413 and pulled == []


def test_a_chunked_body_is_cut_at_the_limit(client):
    limit = client.runtime.settings.server.max_body_bytes
    block = b" " * 16384
    h = {
        "Host": "127.0.0.1:8000",
        "Content-Type": "application/json",
        "Transfer-Encoding": "chunked",
    } | AUTH
    status, pulled = _asgi(client.app, "PUT", "/api/params", h, [block] * 16384)  # 256 MB
    assert status == 413
    assert sum(map(len, pulled)) <= limit + len(block)  # read up to the limit, not beyond


def test_bodies_within_the_limits_still_work(disarmed, tmp_path):
    import cv2
    import numpy as np

    client = disarmed
    # an image larger than the JSON limit uploads (its route's limit is the upload limit)
    img = np.random.default_rng(0).integers(0, 255, (320, 320), dtype=np.uint8)
    png = cv2.imencode(".png", img)[1].tobytes()
    assert len(png) > client.runtime.settings.server.max_body_bytes
    r = client.post(
        "/api/calibration/images",
        data={"camera": "left"},
        files={"file": ("a.png", png, "image/png")},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    assert (
        client.delete(f"/api/calibration/images/{r.json()['name']}", headers=AUTH).status_code
        == 204
    )
    # a JSON body with padding up to the limit is read and validated as usual
    params = client.get("/api/params").json()
    text = json.dumps(params)
    padded = text + " " * (client.runtime.settings.server.max_body_bytes - len(text))
    r = client.put(
        "/api/params", content=padded, headers=AUTH | {"Content-Type": "application/json"}
    )
    assert r.status_code == 200, r.text


# -- item 4: the tokenless e-stop, only as JSON -------------------------------------------------


@pytest.mark.parametrize(
    ("headers", "body", "status"),
    [
        ({"Content-Type": "text/plain"}, b"{}", 415),
        ({"Content-Type": "text/plain;charset=UTF-8", "Origin": EVIL}, b"{}", 403),
        ({"Content-Type": "application/x-www-form-urlencoded"}, b"a=1", 415),
        ({"Content-Type": "multipart/form-data; boundary=x"}, b"--x--\r\n", 415),
        ({}, b"", 415),  # no type: what fetch(..., {mode: "no-cors", body: blob}) sends
        ({}, b"{}", 415),
        ({"Content-Type": "application/json", "Origin": EVIL}, b"{}", 403),
    ],
)
def test_the_estop_cannot_be_sent_by_another_site(disarmed, headers, body, status):
    client = disarmed
    armed = client.post("/api/arm", headers=AUTH)
    assert armed.status_code == 200, armed.text
    r = client.post("/api/estop", content=body, headers=headers)
    assert r.status_code == status, r.text
    assert _mode(client) in ("armed", "waiting")


@pytest.mark.parametrize("body", [b"{}", b'{"reason": "scripted stop"}'])
def test_the_estop_as_json_needs_no_token(disarmed, body):
    client = disarmed
    client.post("/api/arm", headers=AUTH)
    r = client.post("/api/estop", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 200 and r.json()["mode"] == "e-stopped"


def test_the_dashboards_estop_button_sends_json():
    from pathlib import Path

    js = (Path(__file__).parent.parent / "web" / "app.js").read_text()
    line = next(x for x in js.splitlines() if '"/api/estop"' in x)
    assert "{}" in line  # command(label, path, body): a JSON body, so Content-Type is JSON


# -- item 6: throws bounded on every axis, no non-finite value anywhere ------------------------

GOOD_THROW = {"position": [3.0, 0.1, 1.4], "velocity": [-4.0, 0.0, 3.0], "spin": [0, -60, 0]}


@pytest.mark.parametrize(
    ("field", "axis", "value"),
    [
        ("position", 0, 1e300),
        ("position", 0, -7.0),
        ("position", 1, 1e9),
        ("position", 1, -6.5),
        ("position", 2, 0.0),
        ("position", 2, 3.5),
        ("velocity", 0, -16.0),
        ("velocity", 1, 15.5),
        ("velocity", 2, 1e6),
        ("spin", 0, 601.0),
        ("spin", 1, -1e4),
        ("spin", 2, 1e300),
    ],
)
def test_a_throw_out_of_reach_is_refused_naming_the_axis(client, field, axis, value):
    body = json.loads(json.dumps(GOOD_THROW))
    body[field][axis] = value
    r = client.post("/api/sim/throw", json=body, headers=AUTH)
    assert r.status_code == 422, r.text
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", field, axis]


def test_throw_bounds_are_in_the_schema(client):
    schema = client.get("/openapi.json").json()["components"]["schemas"]["ThrowIn"]
    for field in ("position", "velocity", "spin"):
        items = schema["properties"][field]["prefixItems"]
        assert len(items) == 3
        for item in items:
            assert ("minimum" in item or "exclusiveMinimum" in item) and "maximum" in item


def _float_params(client) -> list[str]:
    params = client.get("/api/params").json()
    return [k for k, v in params.items() if isinstance(v, float)]


NON_FINITE = ["NaN", "Infinity", "-Infinity"]


def _routes_with_numbers(client):
    """(method, path, body template, field) for every number any parameter route takes."""
    params = client.get("/api/params").json()
    out = [("PUT", "/api/params", params, [k]) for k in _float_params(client)]
    out += [("POST", "/api/sim/throw", GOOD_THROW, [f, i]) for f in GOOD_THROW for i in range(3)]
    out += [
        ("POST", "/api/calibration/camera", {"square_m": 0.025}, ["square_m"]),
        ("POST", "/api/calibration/deadtime", {"steps": 10}, ["steps"]),
    ]
    return out


def test_every_parameter_route_refuses_non_finite_numbers(disarmed):
    client = disarmed
    before = client.get("/api/params").json()
    routes = _routes_with_numbers(client)
    assert len(routes) == 14 + 9 + 2  # every float parameter, every throw axis, calibration
    checked = 0
    for method, path, template, where in routes:
        for bad in NON_FINITE:
            body = json.loads(json.dumps(template))
            node = body
            for key in where[:-1]:
                node = node[key]
            node[where[-1]] = "__BAD__"
            text = json.dumps(body).replace('"__BAD__"', bad)
            r = client.request(
                method, path, content=text, headers=AUTH | {"Content-Type": "application/json"}
            )
            assert r.status_code == 422, (path, where, bad, r.text)
            assert r.json()["detail"][0]["loc"][1:] == where
            checked += 1
    assert checked == 3 * len(routes)
    assert client.get("/api/params").json() == before
    assert client.get("/api/calibration/deadtime").json()["status"] == "idle"  # nothing ran
    for hz in ("nan", "inf", "-inf"):  # and the telemetry's one query number
        url = f"/ws/telemetry?token={TOKEN.value}&hz={hz}"
        with pytest.raises(WebSocketDisconnect), client.websocket_connect(url) as ws:
            ws.receive_text()
    assert math.isfinite(client.runtime.params.pid_kp)


# -- item 8: how the token gets in -------------------------------------------------------------


@pytest.fixture
def no_server(monkeypatch):
    """``juggler serve`` up to the point where uvicorn would start serving."""
    import uvicorn

    started = []
    monkeypatch.setattr(uvicorn.Server, "run", lambda self: started.append(self.config))
    monkeypatch.delenv("JUGGLER_TOKEN", raising=False)
    return started


def _serve_args(tmp_path, *extra):
    return [
        "serve",
        "--viser-port",
        "0",
        "--port",
        "0",
        "--set",
        f"recordings.dir={tmp_path / 'rec'}",
        "--set",
        f"server.token_file={tmp_path / 'default-token'}",
        # the token's ways in are the server's: its runtime in a thread (a process of its
        # own is tests/test_server_lifecycle.py's), 8 → 2 s a test
        "--set",
        "server.runtime=thread",
        *extra,
    ]


def test_the_token_file_flag_is_a_way_in(tmp_path, no_server, capsys):
    import os

    path = tmp_path / "token"
    path.write_text("file-token-0123456789abcdef\n")
    os.chmod(path, 0o600)
    # it counts as the explicit token a bind beyond loopback needs
    assert main(_serve_args(tmp_path, "--token-file", str(path), "--host", "0.0.0.0")) == 0
    out = capsys.readouterr()
    assert f"API token from {path}" in out.out and "warning" not in out.err
    assert "--allow-host NAME" in out.out  # elsewhere, browsers need a configured name
    assert "file-token" not in out.out + out.err  # never printed
    assert len(no_server) == 1 and not (tmp_path / "default-token").exists()


def test_a_missing_token_file_is_refused_saying_how_to_make_one(tmp_path, no_server, capsys):
    assert main(_serve_args(tmp_path, "--token-file", str(tmp_path / "nope"))) == 2
    err = capsys.readouterr().err
    assert "not found" in err and "chmod 600" in err and not no_server


def test_the_token_flag_warns_that_others_can_read_it(tmp_path, no_server, capsys):
    assert main(_serve_args(tmp_path, "--token", "flag-token-0123456789abcdef")) == 0
    err = capsys.readouterr().err
    assert "--token is visible to every user" in err and "--token-file" in err
    assert "JUGGLER_TOKEN" in err


def test_the_environment_is_a_way_in(tmp_path, no_server, capsys, monkeypatch):
    monkeypatch.setenv("JUGGLER_TOKEN", "env-token-0123456789abcdef")
    assert main(_serve_args(tmp_path, "--host", "0.0.0.0")) == 0
    assert "warning" not in capsys.readouterr().err and len(no_server) == 1


def test_the_ways_in_are_documented(capsys):
    from pathlib import Path

    with pytest.raises(SystemExit):
        main(["serve", "--help"])
    help_text = " ".join(capsys.readouterr().out.split())
    assert "--token-file FILE" in help_text and "visible to other users" in help_text
    readme = (Path(__file__).parent.parent / "README.md").read_text()
    assert "--token-file" in readme and "JUGGLER_TOKEN" in readme
