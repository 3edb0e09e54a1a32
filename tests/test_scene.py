"""The 3D view: its geometry (forecast, uncertainty ellipse) and its lifecycle on a real viser
server (draws snapshots, commands reach the runtime, port and thread gone after stop). What its
panel offers, seen by a websocket client, is in ``test_security_view``."""

import threading
import time

import httpx
import numpy as np
import pytest

from app.loop import params_from_settings
from app.scene import (
    Scene3D,
    closed_polyline_segments,
    forecast_points,
    polyline_segments,
    uncertainty_ellipse,
)
from app.state import Mode, SystemState, TransitionRefused
from core.frames import make_transform, rot_x
from core.physics import FlightModel, find_impacts
from core.prediction import ImpactPrediction
from core.settings import Settings

from .conftest import free_port, port_is_free


@pytest.mark.parametrize("seed", range(5))
def test_ellipse_points_lie_on_the_sigma_contour(seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(2, 2)) * 0.02
    cov = A @ A.T + 1e-6 * np.eye(2)
    center = rng.normal(size=3)
    pts = uncertainty_ellipse(center, cov, sigma=2.0, n=64)
    assert pts.shape == (64, 3)
    np.testing.assert_allclose(pts[:, 2], center[2])
    d = pts[:, :2] - center[:2]
    mahalanobis2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d)
    np.testing.assert_allclose(mahalanobis2, 4.0, rtol=1e-9)


def test_degenerate_covariance_gives_a_point_not_nan():
    pts = uncertainty_ellipse(np.array([0.5, 0.0, 0.45]), np.zeros((2, 2)))
    assert np.all(np.isfinite(pts))
    np.testing.assert_allclose(pts[:, :2], [[0.5, 0.0]] * len(pts))


def test_forecast_ends_at_the_predicted_impact(model: FlightModel):
    state = np.array([2.5, 0.1, 1.4, -4.0, -0.1, 2.2, 0.0, -40.0, 5.0])
    hit = find_impacts(state[None], 0.45, model)
    assert hit.found[0]
    path = forecast_points(state, float(hit.dt[0]), model, n=40)
    assert path.shape == (41, 3)
    np.testing.assert_allclose(path[0], state[:3])
    np.testing.assert_allclose(path[-1], hit.states[0, :3], atol=1e-4)
    assert path[:, 0].tolist() == sorted(path[:, 0].tolist(), reverse=True)  # flies along -x


def test_segments_helpers():
    pts = np.arange(12, dtype=float).reshape(4, 3)
    seg = polyline_segments(pts)
    assert seg.shape == (3, 2, 3) and np.array_equal(seg[1, 0], seg[0, 1])
    loop = closed_polyline_segments(pts)
    assert loop.shape == (4, 2, 3) and np.array_equal(loop[-1, 1], pts[0])


class _FakeRuntime:
    """The runtime contract the view uses, with one scripted snapshot."""

    def __init__(self, settings: Settings, state: SystemState):
        self.params = params_from_settings(settings)
        self._state = state
        self.commands: list[str] = []

    def state(self) -> SystemState:
        return self._state

    def arm(self) -> None:
        self.commands.append("arm")
        raise TransitionRefused("cannot arm while e-stopped: reset first")

    def disarm(self) -> None:
        self.commands.append("disarm")

    def estop(self, reason: str = "") -> None:
        self.commands.append(f"estop:{reason}")

    def throw(self, throw=None) -> None:
        self.commands.append("throw")


def _snapshot() -> SystemState:
    cov = np.diag([4e-4, 1e-4, 1e-6, 0.01, 0.01, 0.01, 1e-4])
    pred = ImpactPrediction(
        n=12,
        t_measurement=1.0,
        position=np.array([0.52, 0.01, 0.45]),
        velocity=np.array([-3.0, 0.0, -3.5]),
        time=1.35,
        cov=cov,
    )
    return SystemState(
        t=1.0,
        mode=Mode.TRACKING,
        ball=np.array([1.6, 0.05, 1.2]),
        estimate=np.array([1.6, 0.05, 1.2, -3.0, 0.0, 1.0, 0.0, 0.0, 0.0]),
        prediction=pred,
        racket_pose=make_transform(rot_x(0.1), np.array([0.5, 0.0, 0.45])),
        joints=np.radians([0.0, -90.0, 90.0, 0.0, 45.0, 0.0]),
        throw_id=3,
    )


def test_scene_serves_draws_and_stops_cleanly():
    vport = free_port()
    s = Settings()
    s = s.model_copy(update={"server": s.server.model_copy(update={"viser_port": vport})})
    runtime = _FakeRuntime(s, _snapshot())
    before = {t.ident for t in threading.enumerate()}
    scene = Scene3D(s, runtime)
    scene.start()
    try:
        assert scene.port == vport
        assert httpx.get(f"http://127.0.0.1:{vport}/", timeout=5).status_code == 200
        deadline = time.monotonic() + 5
        while scene.frames_drawn == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert scene.frames_drawn == 1
        time.sleep(0.15)
        assert scene.frames_drawn == 1  # the same snapshot is not redrawn
        h = scene._handles
        assert h["ball"].visible and h["impact"].visible and h["ellipse"].visible
        assert h["forecast"].visible and h["racket"].visible
        np.testing.assert_allclose(h["impact"].position, [0.52, 0.01, 0.45], atol=1e-6)
        ring = np.asarray(h["ellipse"].points)[:, 0, :]
        # 2σ ellipse of x std 20 mm, y std 10 mm
        np.testing.assert_allclose(np.ptp(ring[:, 0]), 0.08, rtol=0.01)
        np.testing.assert_allclose(np.ptp(ring[:, 1]), 0.04, rtol=0.01)
        assert h["arm"].visible and np.asarray(h["arm"].points).shape == (7, 2, 3)
        # buttons go to the runtime; refusals are shown, not raised
        scene._command("arm", runtime.arm)
        assert "refused: cannot arm while e-stopped" in scene._message.content
        scene._command("e-stop", lambda: runtime.estop("e-stop from the 3D view"))
        assert runtime.commands == ["arm", "estop:e-stop from the 3D view"]
        assert scene._message.content == "e-stop: ok"
    finally:
        scene.stop()
    deadline = time.monotonic() + 5
    while not port_is_free(vport) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert port_is_free(vport)
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        leftover = [t for t in threading.enumerate() if t.ident not in before and t.is_alive()]
        if not leftover:
            break
        time.sleep(0.05)
    assert not leftover, leftover


def test_a_bad_snapshot_does_not_kill_the_view():
    s = Settings()
    s = s.model_copy(update={"server": s.server.model_copy(update={"viser_port": free_port()})})
    runtime = _FakeRuntime(s, SystemState(ball=np.array([np.nan, 0.0, 1.0])))
    scene = Scene3D(s, runtime, rate_hz=50.0)
    scene.start()
    try:
        time.sleep(0.2)
        assert scene.frames_drawn == 1 and not scene._handles["ball"].visible
        runtime._state = _snapshot()
        deadline = time.monotonic() + 5
        while not scene._handles["racket"].visible and time.monotonic() < deadline:
            time.sleep(0.02)
        assert scene._handles["racket"].visible
    finally:
        scene.stop()
