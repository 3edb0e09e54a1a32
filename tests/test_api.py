"""REST API against the real runtime on the simulated rig (3D view off): auth on every
state-changing endpoint, 409 with the state machine's reason, 422 naming the field, throws,
faults, calibration jobs and the file-system boundary."""

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fastapi.testclient import TestClient
from hypothesis import given, settings
from hypothesis import strategies as st

from app.api import StateOut, ThrowsFileError, parse_throws
from app.auth import ApiToken
from app.runtime import Runtime
from app.server import create_app
from core.settings import Settings
from core.throws import Throw

TOKEN = ApiToken("api-test-token-0123456789", "settings")
AUTH = {"Authorization": f"Bearer {TOKEN.value}"}


def _settings(tmp_path) -> Settings:
    s = Settings()
    return s.model_copy(
        update={
            # the test client's host name is allowed like an operator's would be
            "server": s.server.model_copy(
                update={
                    "calibration_dir": tmp_path / "calibration",
                    "allowed_hosts": ("testserver",),
                }
            ),
            "robot": s.robot.model_copy(
                update={"rsi": s.robot.rsi.model_copy(update={"listen_port": 0})}
            ),
            "recordings": s.recordings.model_copy(update={"dir": tmp_path / "recordings"}),
            "sim": s.sim.model_copy(update={"auto_throw": False}),
            # a shared 2-core machine: tolerate scheduling hiccups (the default is 0.25 s)
            "safety": s.safety.model_copy(update={"watchdog_s": 1.0}),
        }
    )


@pytest.fixture
def client(tmp_path):
    runtime = Runtime(_settings(tmp_path))
    with TestClient(create_app(runtime, token=TOKEN, scene=False)) as c:
        c.runtime = runtime
        yield c
    assert not runtime.running


def _wait(pred, timeout=3.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


STATE_CHANGING = [
    ("post", "/api/arm", None),
    ("post", "/api/disarm", None),
    ("post", "/api/reset", None),
    ("put", "/api/params", "params"),
    ("post", "/api/sim/throw", None),
    ("post", "/api/sim/fault", {"spec": "desync"}),
    ("post", "/api/calibration/deadtime", None),
    ("post", "/api/calibration/camera", {}),
    ("post", "/api/calibration/camera/apply", None),
    ("delete", "/api/calibration/images/left-0123456789abcdef.png", None),
]


@pytest.mark.parametrize(("method", "path", "body"), STATE_CHANGING)
def test_state_changing_endpoints_need_the_token(client, method, path, body):
    if body == "params":
        body = client.get("/api/params").json()
    before = client.get("/api/state").json()["mode"]
    for headers in ({}, {"Authorization": "Bearer not-the-token-0123456789"}):
        r = client.request(method, path, json=body, headers=headers)
        assert r.status_code == 401, (path, r.text)
    assert client.get("/api/state").json()["mode"] == before


def test_uploads_need_the_token(client):
    r = client.post(
        "/api/calibration/images",
        data={"camera": "left"},
        files={"file": ("a.png", _png(), "image/png")},
    )
    assert r.status_code == 401


def test_estop_works_without_a_token_from_any_mode(client):
    assert client.post("/api/estop", json={}).json()["mode"] == "e-stopped"
    assert "e-stopped: reset first" in client.get("/api/state").json()["arm_blockers"]
    assert client.post("/api/reset", headers=AUTH).json()["mode"] == "disarmed"
    # the e-stop stopped RSI on the controller: arming waits for its restart (the simulated
    # rig's reset restarts it)
    assert _wait(lambda: not client.get("/api/state").json()["arm_blockers"], 5.0)
    assert client.post("/api/arm", headers=AUTH).json()["mode"] == "armed"
    assert client.post("/api/estop", json={}).json()["mode"] == "e-stopped"


def test_transitions_and_refusals_with_reasons(client):
    assert client.post("/api/arm", headers=AUTH).json()["mode"] == "armed"
    r = client.post("/api/arm", headers=AUTH)
    assert r.status_code == 409 and "already armed" in r.json()["detail"]
    assert client.post("/api/disarm", headers=AUTH).json()["mode"] == "disarmed"
    r = client.post("/api/reset", headers=AUTH)
    assert r.status_code == 409 and "reset only from" in r.json()["detail"]
    client.post("/api/estop", json={})
    r = client.post("/api/arm", headers=AUTH)
    assert r.status_code == 409 and "reset first" in r.json()["detail"]
    assert client.get("/api/state").json()["mode"] == "e-stopped"


def test_state_is_a_typed_snapshot(client):
    data = client.get("/api/state").json()
    StateOut.model_validate(data)
    assert data["mode"] == "disarmed" and data["bounces"] == 0
    assert set(data["rsi"]) >= {"cycle_ms", "late_replies", "delay", "connected"}
    assert set(data["cameras"]) >= {"fps", "desyncs"}


def test_params_round_trip_and_are_applied(client):
    p = client.get("/api/params").json()
    p.update(pid_kp=1.25, predictor="linear", apex_height_m=0.9)
    r = client.put("/api/params", json=p, headers=AUTH)
    assert r.status_code == 200, r.text
    assert client.get("/api/params").json() == p
    assert _wait(lambda: client.runtime.settings.controller.pid_kp == 1.25)
    assert client.runtime.settings.predictor.kind == "linear"


@pytest.mark.parametrize(
    ("field", "value", "msg"),
    [
        ("pid_kp", 99.0, "less than or equal to 10"),
        ("t0_s", -0.1, "greater than or equal to 0"),
        ("predictor", "kalman", "pattern"),
        ("impact_height_m", "high", "valid number"),
        ("converge_pos_std_m", 0.0, "greater than 0"),
    ],
)
def test_bad_params_get_422_naming_the_field_and_change_nothing(client, field, value, msg):
    before = client.get("/api/params").json()
    body = before | {field: value}
    r = client.put("/api/params", json=body, headers=AUTH)
    assert r.status_code == 422
    (err,) = r.json()["detail"]
    assert err["loc"] == ["body", field] and msg in err["msg"]
    assert client.get("/api/params").json() == before


def test_unknown_and_missing_params_are_named(client):
    body = client.get("/api/params").json()
    r = client.put("/api/params", json=body | {"gain": 1}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "gain"]
    del body["pid_ki"]
    r = client.put("/api/params", json=body, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "pid_ki"]


def test_random_and_explicit_throws_fly(client):
    assert client.get("/api/state").json()["ball_truth"] is None  # auto-throw is off
    r = client.post("/api/sim/throw", headers=AUTH)
    assert r.status_code == 200, r.text
    assert r.json()["throw"] is not None  # the random release state the rig used
    assert _wait(lambda: client.get("/api/state").json()["ball_truth"] is not None)
    client.runtime.sim.remove_ball()  # a new throw only once the ball is out of play
    throw = {"position": [3.0, 0.1, 1.4], "velocity": [-1.0, -0.1, 4.0], "spin": [0.0, -60.0, 0.0]}
    r = client.post("/api/sim/throw", json=throw, headers=AUTH)
    assert r.status_code == 200 and r.json()["throw"] == throw

    def lobbed() -> bool:  # the new ball: still near its release x, well above its release z
        p = client.get("/api/state").json()["ball_truth"]
        return p is not None and p[0] > 2.6 and p[2] > 1.7

    assert _wait(lobbed)


@pytest.mark.parametrize(
    ("body", "where", "msg"),
    [
        ({"position": [3, 0, -1], "velocity": [-4, 0, 2]}, "position", "greater than 0"),
        ({"position": [3, 0, 1], "velocity": [-40, 0, 2]}, "velocity", "greater than or equal"),
        (
            {"position": [3, 0, 1], "velocity": [-4, 0, 2], "spin": [0, 5000, 0]},
            "spin",
            "less than or equal to 600",
        ),
        ({"position": [3, 0], "velocity": [-4, 0, 2]}, "position", "Field required"),
        ({"position": [3, 0, 1], "velocity": [-4, 0, 2], "mass": 1}, "mass", "Extra inputs"),
        ({"velocity": [-4, 0, 2]}, "position", "Field required"),
    ],
)
def test_bad_throws_get_422_naming_the_field(client, body, where, msg):
    r = client.post("/api/sim/throw", json=body, headers=AUTH)
    assert r.status_code == 422
    err = r.json()["detail"][0]
    assert where in err["loc"] and msg in err["msg"]


def test_non_finite_throw_values_are_refused(client):
    raw = '{"position": [NaN, 0, 1], "velocity": [-4, 0, 2]}'
    r = client.post(
        "/api/sim/throw", content=raw, headers=AUTH | {"Content-Type": "application/json"}
    )
    assert r.status_code == 422 and "finite" in json.dumps(r.json())


def test_faults_are_injected_or_refused_with_the_bad_part(client):
    r = client.post("/api/sim/fault", json={"spec": "drop:0.02,udp-loss:0.01"}, headers=AUTH)
    assert r.status_code == 200
    assert _wait(lambda: "drop:0.02" in client.get("/api/state").json()["faults"])
    r = client.post("/api/sim/fault", json={"spec": "meteor"}, headers=AUTH)
    assert r.status_code == 422 and "unknown fault 'meteor'" in r.json()["detail"][0]["msg"]
    r = client.post("/api/sim/fault", json={"spec": "drop:7"}, headers=AUTH)
    assert r.status_code == 422 and "drop:7" in r.json()["detail"][0]["msg"]


def test_every_endpoint_is_documented(client):
    spec = client.get("/openapi.json").json()
    paths = spec["paths"]
    for path in [
        "/api/state",
        "/api/arm",
        "/api/disarm",
        "/api/estop",
        "/api/reset",
        "/api/params",
        "/api/sim/throw",
        "/api/sim/fault",
        "/api/calibration",
        "/api/calibration/deadtime",
        "/api/calibration/images",
        "/api/calibration/camera",
        "/api/health",
    ]:
        assert path in paths, path
    assert "HTTPBearer" in spec["components"]["securitySchemes"]
    assert client.get("/docs").status_code == 200


# -- throws file format ------------------------------------------------------------------------


def test_throws_file_round_trip():
    throws = [
        Throw(np.array([3.0, 0.0, 1.5]), np.array([-4.0, 0.2, 2.5]), np.array([0.0, -50.0, 3.0])),
        Throw(np.array([2.5, -0.3, 1.1]), np.array([-3.5, 0.4, 3.0]), np.zeros(3)),
    ]
    text = json.dumps([t.to_json() for t in throws])
    back = parse_throws(text)
    for a, b in zip(throws, back, strict=True):
        np.testing.assert_array_equal(a.state, b.state)
    (single,) = parse_throws(json.dumps(throws[0].to_json()))
    np.testing.assert_array_equal(single.state, throws[0].state)


@pytest.mark.parametrize(
    ("text", "msg"),
    [
        ("[", "not valid JSON"),
        ("[]", "no throws"),
        (
            '[{"position": [1, 2, 3], "velocity": [0, 0, 1]}, {"position": [1, 2]}]',
            "throw 1: position",
        ),
        ('[{"position": [1, 2, 3], "velocity": "fast"}]', "throw 0: velocity"),
    ],
)
def test_throws_file_errors_name_the_throw_and_field(text, msg):
    with pytest.raises(ThrowsFileError, match=msg):
        parse_throws(text, "throws.json")


@settings(max_examples=150, deadline=None)
@given(st.binary(max_size=200))
def test_throws_file_parser_raises_only_its_own_error(data):
    try:
        parse_throws(data.decode("utf-8", errors="replace"))
    except ThrowsFileError:
        pass


# -- calibration -------------------------------------------------------------------------------


def _png(seed: int = 0) -> bytes:
    img = np.random.default_rng(seed).integers(0, 255, (48, 64), dtype=np.uint8)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    return buf.tobytes()


def test_calibration_images_upload_list_delete_inside_the_folder(client, tmp_path):
    overview = client.get("/api/calibration").json()
    assert overview["cameras"] == ["left", "right"] and overview["images"] == []
    r = client.post(
        "/api/calibration/images",
        data={"camera": "left"},
        files={"file": ("../../evil.png", _png(), "image/png")},
        headers=AUTH,
    )
    assert r.status_code == 201, r.text
    name = r.json()["name"]
    assert name.startswith("left-") and name.endswith(".png") and "evil" not in name
    stored = list((tmp_path / "calibration").iterdir())
    assert [p.name for p in stored] == [name]
    assert not (tmp_path / "evil.png").exists()
    assert [i["name"] for i in client.get("/api/calibration/images").json()] == [name]
    assert client.delete(f"/api/calibration/images/{name}", headers=AUTH).status_code == 204
    assert not any((tmp_path / "calibration").iterdir())
    assert client.delete(f"/api/calibration/images/{name}", headers=AUTH).status_code == 404


@pytest.mark.parametrize(
    "name", ["..%2F..%2Fsecret.png", "token", "left-0123.png", "..", "left-0123456789abcdef.exe"]
)
def test_image_names_outside_the_pattern_never_reach_the_disk(client, tmp_path, name):
    secret = tmp_path / "secret.png"
    secret.write_bytes(b"keep")
    r = client.delete(f"/api/calibration/images/{name}", headers=AUTH)
    assert r.status_code in (400, 404, 405)  # 405: the client normalised ".." away
    assert secret.read_bytes() == b"keep"


def test_uploads_that_are_not_images_or_for_unknown_cameras_are_refused(client):
    r = client.post(
        "/api/calibration/images",
        data={"camera": "left"},
        files={"file": ("a.png", b"#!/bin/sh\nrm -rf /\n", "image/png")},
        headers=AUTH,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "file"]
    assert "not a PNG" in r.json()["detail"][0]["msg"]
    r = client.post(
        "/api/calibration/images",
        data={"camera": "middle"},
        files={"file": ("a.png", _png(), "image/png")},
        headers=AUTH,
    )
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "camera"]
    assert "left, right" in r.json()["detail"][0]["msg"]


def test_static_files_do_not_escape_the_web_folder(client):
    for path in [
        "/static/../app/auth.py",
        "/static/%2e%2e/app/auth.py",
        "/static/..%2Fpyproject.toml",
    ]:
        r = client.get(path)
        assert r.status_code == 404 or "import" not in r.text, path


def test_deadtime_experiment_runs_as_a_job_and_recovers_the_simulated_dead_time(client):
    assert client.runtime.wait_ready(10.0) == ()
    r = client.post("/api/calibration/deadtime", json={"steps": 3}, headers=AUTH)
    assert r.status_code == 202 and r.json()["status"] == "running"
    r = client.post("/api/calibration/deadtime", json={"steps": 3}, headers=AUTH)
    assert r.status_code == 409 and "is running" in r.json()["detail"]
    assert client.get("/api/state").status_code == 200  # the API stays responsive meanwhile
    assert _wait(
        lambda: client.get("/api/calibration/deadtime").json()["status"] != "running", timeout=30
    )
    job = client.get("/api/calibration/deadtime").json()
    assert job["status"] == "done", job["error"]
    cycle_s = job["result"]["cycle_ms"] / 1000.0
    # simulated: 40 ms ± 5 ms jitter; the experiment resolves it to about one cycle
    assert abs(job["result"]["dead_time_s"] - 0.040) < cycle_s
    assert job["result"]["steps"] == 3 and job["finished_at"] >= job["started_at"]
    assert client.get("/api/state").json()["mode"] == "disarmed"  # back, holding


def test_deadtime_experiment_is_refused_while_armed(client):
    assert client.runtime.wait_ready(10.0) == ()
    assert client.post("/api/arm", headers=AUTH).status_code == 200
    r = client.post("/api/calibration/deadtime", json={"steps": 3}, headers=AUTH)
    assert r.status_code == 409 and "disarm" in r.json()["detail"]


def test_deadtime_steps_are_validated(client):
    r = client.post("/api/calibration/deadtime", json={"steps": 0}, headers=AUTH)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "steps"]


def test_a_failing_calibration_job_reports_its_error(client, monkeypatch):
    def experiment(*args):
        raise RuntimeError("robot did not move")

    assert client.runtime.wait_ready(10.0) == ()
    monkeypatch.setattr(client.runtime, "deadtime_experiment", experiment)
    client.post("/api/calibration/deadtime", headers=AUTH)
    assert _wait(lambda: client.get("/api/calibration/deadtime").json()["status"] == "failed")
    assert "robot did not move" in client.get("/api/calibration/deadtime").json()["error"]


def test_apply_without_a_finished_calibration_is_refused(client):
    r = client.post("/api/calibration/camera/apply", headers=AUTH)
    assert r.status_code == 409 and "no finished camera calibration" in r.json()["detail"]


def test_camera_calibration_end_to_end_through_the_api(client, tmp_path):
    """Chessboards as the simulated cameras see them → upload → calibrate → apply → a file
    the calibration module reads back with the rig's focal length and baseline."""
    from app.calibration import load_calibration
    from core.vision import StereoRig
    from hardware.cameras import random_board_poses, render_chessboard

    settings = client.runtime.settings
    rig = StereoRig.from_settings(settings.camera_rig)
    rng = np.random.default_rng(0)
    poses = random_board_poses(
        rig.cameras, (9, 6), 0.08, 4, rng, depth_m=(0.9, 1.8), max_tilt_deg=50.0
    )
    for T in poses:  # upload order pairs the views
        for cam in rig.cameras:
            img = render_chessboard(cam, T, (9, 6), 0.08, rng, supersample=2)
            ok, buf = cv2.imencode(".png", img)
            r = client.post(
                "/api/calibration/images",
                data={"camera": cam.name},
                files={"file": ("view.png", buf.tobytes(), "image/png")},
                headers=AUTH,
            )
            assert r.status_code == 201, r.text
    r = client.post(
        "/api/calibration/camera",
        json={"board_cols": 9, "board_rows": 6, "square_m": 0.08},
        headers=AUTH,
    )
    assert r.status_code == 202, r.text
    assert _wait(
        lambda: client.get("/api/calibration/camera").json()["status"] != "running", timeout=60
    )
    job = client.get("/api/calibration/camera").json()
    assert job["status"] == "done", job["error"]
    left = job["result"]["cameras"][0]
    assert abs(left["fx"] - settings.camera_rig.cameras[0].fx) < 0.01 * left["fx"]
    assert abs(job["result"]["baseline_m"] - 1.0) < 0.01
    r = client.post("/api/calibration/camera/apply", headers=AUTH)
    assert r.status_code == 200, r.text
    written = Path(r.json()["result"]["applied_to"])
    assert written.is_relative_to(tmp_path)
    back = load_calibration(written)
    assert len(back.rig.cameras) == 2


def test_page_policy_allows_only_itself_and_the_3d_view():
    from app.guard import HostPolicy
    from app.server import page_policy

    policy = page_policy(HostPolicy.from_settings(Settings().server), 8080)
    assert "default-src 'self'" in policy and "frame-ancestors 'none'" in policy
    assert "frame-src http://127.0.0.1:8080 http://localhost:8080;" in policy
    assert policy.count("http") == 2  # nothing else from anywhere
    assert "frame-src 'none'" in page_policy(HostPolicy.from_settings(Settings().server), None)


def test_page_is_served_with_its_policy_and_without_the_token(client):
    r = client.get("/")
    assert r.status_code == 200 and "juggler" in r.text
    assert "frame-src 'none'" in r.headers["content-security-policy"]  # 3D view off here
    assert r.headers["cache-control"] == "no-store"
    assert TOKEN.value not in r.text


def test_a_cut_off_recording_is_recovered_at_start_and_listed_as_recovered(tmp_path):
    from tests.test_recordings import _chunked_recording

    settings = _settings(tmp_path)
    folder = settings.recordings.dir
    folder.mkdir(parents=True)
    whole = _chunked_recording(tmp_path / "src")
    data = whole.read_bytes()
    (folder / f"{whole.stem}.mcap.part").write_bytes(data[: len(data) * 2 // 3])  # a crash
    runtime = Runtime(settings)
    with TestClient(create_app(runtime, token=TOKEN, scene=False)) as c:
        assert _wait(lambda: any(r["recovered"] for r in c.get("/api/recordings").json()), 10)
        (info,) = c.get("/api/recordings").json()
        assert info["id"] == whole.stem
        assert c.get(f"/api/recordings/{info['id']}").status_code == 200


def test_a_throw_is_a_resource_until_it_is_over(client):
    assert client.runtime.wait_ready(10.0) == ()
    r = client.post("/api/sim/throw", headers=AUTH)  # disarmed: the ball just flies
    assert r.status_code == 200 and r.json()["throw_id"] is None
    r = client.post("/api/sim/throw", headers=AUTH)
    assert r.status_code == 409 and "in play" in r.json()["detail"]
    client.runtime.sim.remove_ball()  # the operator picks it up from the floor
    assert client.runtime.wait_ready(10.0) == ()
    r = client.post("/api/arm", headers=AUTH)
    assert r.status_code == 200, r.json()
    assert _wait(lambda: client.get("/api/state").json()["mode"] == "waiting")
    r = client.post("/api/sim/throw", headers=AUTH)
    throw_id = r.json()["throw_id"]
    assert r.status_code == 200 and throw_id >= 1
    assert client.get(f"/api/throws/{throw_id}").json()["state"] in ("thrown", "tracking")
    r = client.post("/api/sim/throw", headers=AUTH)
    assert r.status_code == 409 and f"throw {throw_id}" in r.json()["detail"]
    assert _wait(lambda: client.get(f"/api/throws/{throw_id}").json()["state"] != "thrown", 5.0)
    assert client.post("/api/disarm", headers=AUTH).status_code == 200
    rec = client.get(f"/api/throws/{throw_id}").json()
    assert rec["state"] == "over" and rec["end"] == "disarmed by operator"
    assert rec["started_wall"] <= rec["ended_wall"]
    assert client.get("/api/throws").json()[0]["id"] == throw_id  # newest first
    assert client.get("/api/throws/999").status_code == 404
    assert client.get("/api/state").json()["bounces"] == 0


def test_auto_throw_is_off_unless_asked_for(client):
    assert client.get("/api/state").json()["auto_throw"] is False
    r = client.put("/api/sim/auto-throw", json={"on": True}, headers=AUTH)
    assert r.status_code == 200 and client.runtime.sim.auto_throw is True
    assert client.put("/api/sim/auto-throw", json={"on": True}).status_code == 401


def test_apps_with_the_same_routes_share_the_document_but_each_has_its_own_copy(tmp_path):
    """The OpenAPI document is built once per set of routes and texts (it takes a second):
    a different body limit is a different document, and editing one app's leaves the
    others' alone."""
    s = _settings(tmp_path)
    small = s.model_copy(update={"server": s.server.model_copy(update={"max_body_bytes": 4096})})
    a, b = (create_app(Runtime(s), token=TOKEN, scene=False) for _ in range(2))
    c = create_app(Runtime(small), token=TOKEN, scene=False)
    assert a.openapi() == b.openapi() and a.openapi() is not b.openapi()
    a.openapi()["info"]["title"] = "changed"
    assert b.openapi()["info"]["title"] == "juggler"
    assert "4096 bytes" in c.openapi()["info"]["description"]
    assert "4096 bytes" not in b.openapi()["info"]["description"]
    with TestClient(c) as client:  # the guard enforces the smaller limit it was built with
        r = client.put("/api/params", headers=AUTH, content=b"{" + b" " * 5000 + b"}")
        assert r.status_code == 413
