"""The live 3D view (viser, its own port and update thread).

Shows the ball and its trail, the predicted flight to the impact plane with the impact point
and its 2σ uncertainty ellipse, the racket, the KR 5 arm (line primitives through the joint
frames of ``core.kinematics``), both cameras as frustums, the work zone, floor and base frame.

The view changes nothing on its own: its panel offers only Disarm and E-stop, on every bind.
viser has no login, and a token typed into its panel would be shared GUI state, sent to every
connected viewer, so arming and throwing stay with the token-checked dashboard and API. Its
port checks Host and Origin like the API's (``app.guard.guarded_viser_server``), so no other
web site can open its websocket through the operator's browser.

``Scene3D`` reads ``runtime.state()`` at ~30 Hz on its own thread and is never called from
the real-time path; each frame's updates go out together (``server.atomic()``). It binds the
server's host (127.0.0.1 by default).
"""

from __future__ import annotations

import logging
import math
import threading
from collections import deque
from typing import Any, Protocol

import numpy as np
import numpy.typing as npt
import viser

from app.guard import HostPolicy, guarded_viser_server
from app.state import SystemState, TransitionRefused, TunableParams
from core.frames import look_at, matrix_to_quat_wxyz
from core.physics import FlightModel, propagate
from core.prediction import ImpactPrediction
from core.settings import Settings

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

RATE_HZ = 30.0
TRAIL_LENGTH = 120
FORECAST_POINTS = 40
ELLIPSE_SIGMA = 2.0
ELLIPSE_POINTS = 48
ARM_COLOR = (255, 102, 0)  # KUKA orange
BALL_COLOR = (255, 140, 0)


class SceneRuntime(Protocol):
    """What the view needs of ``app.runtime.Runtime`` (contract in ``app.state``)."""

    @property
    def params(self) -> TunableParams: ...

    def state(self) -> SystemState: ...
    def disarm(self) -> None: ...
    def estop(self, reason: str = ...) -> None: ...


def forecast_points(
    estimate: FloatArray, duration_s: float, model: FlightModel, n: int = FORECAST_POINTS
) -> FloatArray:
    """(n + 1, 3) positions along the predicted flight from ``estimate`` (9,) over ``duration_s``."""
    dt = max(duration_s, 0.0) / n
    out = np.empty((n + 1, 3))
    s = np.asarray(estimate, dtype=np.float64)
    out[0] = s[:3]
    for i in range(1, n + 1):
        s = propagate(s, dt, model, h=min(dt, 0.01) if dt > 0.0 else 0.01)
        out[i] = s[:3]
    return out


def uncertainty_ellipse(
    center: FloatArray, cov_xy: FloatArray, sigma: float = ELLIPSE_SIGMA, n: int = ELLIPSE_POINTS
) -> FloatArray:
    """(n, 3) points of the ``sigma``-σ ellipse of a 2×2 position covariance, in the plane z = center z."""
    cov = 0.5 * (np.asarray(cov_xy, dtype=np.float64) + np.asarray(cov_xy, dtype=np.float64).T)
    evals, evecs = np.linalg.eigh(cov)
    radii = sigma * np.sqrt(np.clip(evals, 0.0, None))
    angle = np.linspace(0.0, 2.0 * math.pi, n, endpoint=False)
    circle = np.stack([np.cos(angle) * radii[0], np.sin(angle) * radii[1]])
    xy = (evecs @ circle).T + np.asarray(center[:2])
    return np.column_stack([xy, np.full(n, float(center[2]))])


def closed_polyline_segments(points: FloatArray) -> FloatArray:
    """(n, 3) points of a closed loop → (n, 2, 3) line segments."""
    return np.stack([points, np.roll(points, -1, axis=0)], axis=1)


def polyline_segments(points: FloatArray) -> FloatArray:
    """(n, 3) points of an open polyline → (n - 1, 2, 3) line segments."""
    return np.stack([points[:-1], points[1:]], axis=1)


def _joint_frames() -> Any:
    """``core.kinematics.joint_frames`` when the kinematics package provides it, else None."""
    try:
        from core.kinematics import joint_frames
    except ImportError:
        return None
    return joint_frames


class Scene3D:
    """The 3D view of ``runtime``: ``start()`` serves it and updates it, ``stop()`` ends both."""

    def __init__(
        self,
        settings: Settings,
        runtime: SceneRuntime,
        hosts: HostPolicy | None = None,
        rate_hz: float = RATE_HZ,
    ) -> None:
        self.settings = settings
        self.runtime = runtime
        self.hosts = hosts if hosts is not None else HostPolicy.from_settings(settings.server)
        self.rate_hz = rate_hz
        self.server: viser.ViserServer | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._trail: deque[FloatArray] = deque(maxlen=TRAIL_LENGTH)
        self._last_state: SystemState | None = None
        self._last_throw = -1
        self._handles: dict[str, Any] = {}
        self.frames_drawn = 0

    @property
    def port(self) -> int | None:
        return None if self.server is None else self.server.get_port()

    # -- lifecycle -----------------------------------------------------------------------
    def start(self) -> None:
        if self.server is not None:
            return
        s = self.settings.server
        self.server = guarded_viser_server(self.hosts, s.host, s.viser_port)
        self._build_static(self.server)
        self._build_gui(self.server)
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="scene", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self.server is not None:
            self.server.stop()
            self.server = None

    # -- static scene ----------------------------------------------------------------------
    def _build_static(self, server: viser.ViserServer) -> None:
        sc = server.scene
        st = self.settings
        sc.set_up_direction("+z")
        # the work zone and the arm from the side, the thrower's approach in view
        server.initial_camera.position = (1.7, -1.3, 1.05)
        server.initial_camera.look_at = (0.5, 0.0, 0.6)
        server.gui.configure_theme(dark_mode=True, show_share_button=False, control_width="small")
        sc.add_grid(
            "/floor",
            width=6.0,
            height=6.0,
            cell_size=0.25,
            section_size=1.0,
            position=(1.0, 0.0, 0.0),
        )
        sc.add_frame("/robot_base", axes_length=0.3, axes_radius=0.01)
        wz = st.work_zone
        sc.add_box(
            "/work_zone",
            color=(80, 200, 255),
            dimensions=(2 * wz.half_extent_x_m, 2 * wz.half_extent_y_m, wz.z_max_m - wz.z_min_m),
            wireframe=True,
            position=(wz.home_m[0], wz.home_m[1], 0.5 * (wz.z_min_m + wz.z_max_m)),
        )
        rig = st.camera_rig
        for cam in rig.cameras:
            T_world_cam = look_at(
                np.array(cam.position_m), np.array(cam.look_at_m), math.radians(cam.roll_deg)
            )
            sc.add_camera_frustum(
                f"/cameras/{cam.name}",
                fov=2.0 * math.atan2(rig.height / 2.0, cam.fy),
                aspect=rig.width / rig.height,
                scale=0.25,
                color=(200, 200, 200),
                wxyz=matrix_to_quat_wxyz(T_world_cam[:3, :3]),
                position=T_world_cam[:3, 3],
            )
            sc.add_label(f"/cameras/{cam.name}/label", cam.name)
        h = self._handles
        h["ball"] = sc.add_icosphere(
            "/ball", radius=st.ball.radius_m, color=BALL_COLOR, visible=False
        )
        h["trail"] = sc.add_point_cloud(
            "/ball_trail",
            points=np.zeros((1, 3), np.float32),
            colors=(255, 200, 120),
            point_size=0.012,
            point_shape="circle",
            visible=False,
        )
        h["forecast"] = sc.add_line_segments(
            "/prediction/path",
            np.zeros((1, 2, 3), np.float32),
            colors=(80, 255, 120),
            thickness=0.012,
            visible=False,
        )
        h["impact"] = sc.add_icosphere(
            "/prediction/impact", radius=0.012, color=(80, 255, 120), visible=False
        )
        h["ellipse"] = sc.add_line_segments(
            "/prediction/ellipse",
            np.zeros((1, 2, 3), np.float32),
            colors=(255, 255, 80),
            thickness=0.008,
            visible=False,
        )
        h["racket"] = sc.add_cylinder(
            "/racket",
            radius=st.robot.racket_radius_m,
            height=0.01,
            color=(200, 30, 30),
            visible=False,
        )
        h["arm"] = sc.add_line_segments(
            "/arm/links",
            np.zeros((1, 2, 3), np.float32),
            colors=ARM_COLOR,
            thickness=0.07,
            visible=False,
        )
        h["joints"] = sc.add_point_cloud(
            "/arm/joints",
            points=np.zeros((1, 3), np.float32),
            colors=(60, 60, 60),
            point_size=0.09,
            point_shape="circle",
            visible=False,
        )

    def _build_gui(self, server: viser.ViserServer) -> None:
        gui = server.gui
        self._status = gui.add_markdown("**disarmed** · 0 bounces")
        self._message = gui.add_markdown("")
        # only the commands that make the rig safer (see the module docstring)
        actions = {
            "Disarm": ("disarm", "gray", self.runtime.disarm),
            "E-STOP": ("e-stop", "red", lambda: self.runtime.estop("e-stop from the 3D view")),
        }
        gui.add_markdown("Arm and throw from the dashboard: this view has no login.")
        for label, (name, color, action) in actions.items():
            button = gui.add_button(label, color=color)
            button.on_click(lambda _e, name=name, action=action: self._command(name, action))

    def _command(self, name: str, action: Any) -> None:
        """Run one operator command from a viser callback (viser's thread pool)."""
        try:
            action()
            self._message.content = f"{name}: ok"
        except TransitionRefused as exc:
            self._message.content = f"{name} refused: {exc}"

    # -- per frame -------------------------------------------------------------------------
    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        while not self._stop.wait(period):
            try:
                self.draw(self.runtime.state())
            except Exception:  # the view must never take the system down
                log.exception("3D view update failed")

    def _model(self) -> FlightModel:
        p, st = self.runtime.params, self.settings
        return FlightModel.from_coefficients(
            p.drag_coefficient,
            p.magnus_coefficient,
            st.ball.radius_m,
            st.ball.mass_kg,
            st.air.density_kg_m3,
            st.air.gravity_m_s2,
        )

    def draw(self, state: SystemState) -> None:
        """Show one snapshot (skips the work when the snapshot is the one already shown)."""
        if state is self._last_state or self.server is None:
            return
        self._last_state = state
        if state.throw_id != self._last_throw:
            self._trail.clear()
            self._last_throw = state.throw_id
        ball = state.ball if state.ball is not None else state.ball_truth
        if ball is not None and not np.all(np.isfinite(ball)):
            ball = None
        if ball is not None:
            self._trail.append(np.asarray(ball, dtype=np.float32))
        h = self._handles
        with self.server.atomic():
            h["ball"].visible = ball is not None
            if ball is not None:
                h["ball"].position = tuple(float(x) for x in ball)
            if len(self._trail) >= 2:
                h["trail"].points = np.asarray(self._trail, dtype=np.float32)
                h["trail"].visible = True
            else:
                h["trail"].visible = False
            self._draw_prediction(state)
            self._draw_racket(state)
            self._draw_arm(state)
            self._status.content = f"**{state.mode.value}** · {state.bounces} bounces"
        self.frames_drawn += 1

    def _draw_prediction(self, state: SystemState) -> None:
        h = self._handles
        pred = state.prediction
        if not isinstance(pred, ImpactPrediction) or not np.all(np.isfinite(pred.position)):
            for key in ("forecast", "impact", "ellipse"):
                h[key].visible = False
            return
        h["impact"].position = tuple(float(x) for x in pred.position)
        h["impact"].visible = True
        ring = uncertainty_ellipse(pred.position, pred.cov[0:2, 0:2])
        h["ellipse"].points = closed_polyline_segments(ring).astype(np.float32)
        h["ellipse"].visible = True
        est = state.estimate
        if est is not None and np.all(np.isfinite(est)):
            path = forecast_points(est, pred.time - pred.t_measurement, self._model())
            h["forecast"].points = polyline_segments(path).astype(np.float32)
            h["forecast"].visible = True
        else:
            h["forecast"].visible = False

    def _draw_racket(self, state: SystemState) -> None:
        h = self._handles
        T = state.racket_pose
        if T is None or not np.all(np.isfinite(T)):
            h["racket"].visible = False
            return
        h["racket"].wxyz = matrix_to_quat_wxyz(T[:3, :3])
        h["racket"].position = tuple(float(x) for x in T[:3, 3])
        h["racket"].visible = True

    def _draw_arm(self, state: SystemState) -> None:
        h = self._handles
        joint_frames = _joint_frames()
        q = state.joints
        if joint_frames is None or q is None or not np.all(np.isfinite(q)):
            h["arm"].visible = h["joints"].visible = False
            return
        frames = np.asarray(joint_frames(q))
        origins = frames[:, :3, 3]
        # the tool: flange → racket face along the flange axis
        tool = frames[-1, :3, 3] + frames[-1, :3, 2] * self.settings.robot.tool_offset_m
        chain = np.vstack([origins, tool])
        h["arm"].points = polyline_segments(chain).astype(np.float32)
        h["joints"].points = origins.astype(np.float32)
        h["arm"].visible = h["joints"].visible = True
