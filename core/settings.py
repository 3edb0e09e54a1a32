"""Typed settings for the whole rig.

Pure data and validation: loading from TOML, environment and command line lives in
``app.config``. Every model is frozen; a change is a new copy (``model_copy(update=...)``)
so the real-time loop can swap a whole settings object atomically between frames.
Defaults describe the simulated rig of SPEC Sec. 5.
"""

from __future__ import annotations

import ipaddress
from pathlib import Path
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field, SecretStr, field_validator, model_validator

Vec3 = tuple[float, float, float]
# Where the juggler aims its hits, world x and y (m); app.state.TunableParams takes these bounds
TargetX = Annotated[float, Field(ge=0.0, le=1.0)]
TargetY = Annotated[float, Field(ge=-0.5, le=0.5)]


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class BallSettings(_Section):
    radius_m: float = Field(0.020, gt=0.005, le=0.1, description="ball radius")
    mass_kg: float = Field(2.7e-3, gt=1e-4, le=0.1, description="ball mass")


class AirSettings(_Section):
    density_kg_m3: float = Field(1.204, gt=0.5, le=1.5, description="air density (1.204 at 20 °C)")
    gravity_m_s2: float = Field(9.81, gt=9.7, le=9.9)
    drag_coefficient: float = Field(0.4903, ge=0.0, le=1.5, description="C_D (paper's fit)")
    magnus_coefficient: float = Field(0.1418, ge=0.0, le=1.0, description="C_M (paper's fit)")


class CameraSettings(_Section):
    """One pinhole camera with OpenCV distortion; pose as position + look-at point (world)."""

    name: str = Field("left", min_length=1, max_length=32)
    fx: float = Field(420.0, gt=50.0, le=20000.0, description="focal length, px")
    fy: float = Field(420.0, gt=50.0, le=20000.0, description="focal length, px")
    cx: float = Field(320.0, ge=0.0, le=10000.0, description="principal point, px")
    cy: float = Field(240.0, ge=0.0, le=10000.0, description="principal point, px")
    distortion: tuple[float, float, float, float, float] = Field(
        (-0.25, 0.10, 0.0005, -0.0005, 0.0), description="OpenCV k1, k2, p1, p2, k3"
    )
    position_m: Vec3 = (1.3, -2.6, 1.3)
    look_at_m: Vec3 = (1.3, 0.0, 0.8)
    roll_deg: float = Field(0.0, ge=-180.0, le=180.0)


def _default_cameras() -> tuple[CameraSettings, CameraSettings]:
    return (
        # 1 m baseline, 3 m to the side of the throw line: both see every default throw
        # from release to impact (2-3.5 m out, up to 2.8 m high) and the whole work zone
        CameraSettings(name="left", position_m=(1.5, -3.0, 1.3), look_at_m=(1.9, 0.0, 1.2)),
        CameraSettings(
            name="right",
            position_m=(2.5, -3.0, 1.3),
            look_at_m=(1.9, 0.0, 1.2),
            distortion=(-0.24, 0.09, -0.0004, 0.0006, 0.0),
            cx=318.0,
            cy=243.0,
        ),
    )


class CameraRigSettings(_Section):
    source: Literal["sim", "opencv", "genicam", "none"] = Field(
        "sim",
        description="sim: the simulated pair; opencv: V4L2/UVC devices, video files or network "
        "streams; genicam: GigE Vision / USB3 Vision cameras; none: no cameras (the robot link "
        "alone, for commissioning)",
    )
    rate_hz: float = Field(60.0, ge=10.0, le=1000.0)
    width: int = Field(640, ge=64, le=8192)
    height: int = Field(480, ge=64, le=8192)
    exposure_s: float = Field(0.002, gt=0.0, le=0.05)
    noise_dn: float = Field(2.0, ge=0.0, le=50.0, description="sensor noise sigma, digital numbers")
    ball_level_dn: int = Field(230, ge=1, le=255)
    background_dn: int = Field(12, ge=0, le=254)
    distractors: bool = False
    threshold_dn: int = Field(100, ge=1, le=254, description="fixed binarisation threshold")
    min_blob_area_px: float = Field(6.0, ge=1.0, le=1e5, description="smaller blobs are glints")
    max_blob_area_px: float = Field(1500.0, ge=1.0, le=1e6)
    max_blob_aspect: float = Field(
        2.5, ge=1.0, le=50.0, description="major/minor axis, smear incl."
    )
    max_blob_skewness: float = Field(0.3, ge=0.0, le=10.0, description="third-moment asymmetry")
    roi_half_px: int = Field(40, ge=4, le=2000, description="ROI half-size around the hint")
    centroid_std_px: float = Field(
        0.1, gt=0.0, le=10.0, description="centre noise for the covariance"
    )
    max_residual_px: float = Field(
        1.0, gt=0.0, le=100.0, description="stereo pair reprojection gate"
    )
    max_area_ratio: float = Field(
        1.6, gt=1.0, le=100.0, description="blob area vs the projected ball and vs the other camera"
    )
    drop_probability: float = Field(
        0.0, ge=0.0, le=0.5, description="simulated per-camera frame drops"
    )
    cameras: tuple[CameraSettings, CameraSettings] = Field(default_factory=_default_cameras)
    calibration_file: Path | None = None
    devices: tuple[str, str] = ("0", "1")
    """Left, right. OpenCV: a device index ("0"), a device path ("/dev/video0"), a stream URL
    ("http://…", "rtsp://…") or a video file; GenICam: the cameras' serial numbers."""
    trigger: Literal["free", "hardware", "software"] = Field(
        "hardware",
        description="free: free-running, frames paired by host timestamp within the tolerance; "
        "hardware: one trigger line drives both cameras (paired by frame id); software: the PC "
        "triggers both at rate_hz (GenICam)",
    )
    pair_tolerance_s: float | None = Field(
        None,
        gt=0.0,
        le=0.1,
        description="largest time between two frames of one pair; default a quarter period "
        "(triggered) or half a period (free-running)",
    )
    latency_s: float = Field(
        0.0,
        ge=0.0,
        le=0.5,
        description="exposure → host arrival delay, subtracted from the host stamps: OpenCV's "
        "arrival times, GenICam's device timestamps mapped by their least delayed arrival",
    )
    embedded_counter: bool = Field(
        False,
        description="each image carries its trigger's number in its top-left 320×8 px (8×8 "
        "blocks, JPEG-proof), the same on both cameras: frames are paired by it and stamped on "
        "the trigger grid; the strip is blanked before detection",
    )
    fourcc: str | None = Field(
        None, pattern=r"^[A-Za-z0-9 ]{4}$", description="OpenCV pixel format, e.g. MJPG or GREY"
    )
    open_timeout_s: float = Field(5.0, gt=0.0, le=60.0, description="opening a camera")
    read_timeout_s: float = Field(
        1.0,
        ge=0.05,
        le=60.0,
        description="an OpenCV network stream silent this long is reconnected; a shorter "
        "stall is ridden out (the camera watchdog faults an armed rig on its own limit)",
    )
    genicam_backend: Literal["harvesters", "aravis"] = Field(
        "harvesters",
        description="aravis: Aravis speaks GigE Vision and USB3 Vision itself (no vendor "
        "software); harvesters: through the vendor's GenTL producer, genicam_cti_file",
    )
    genicam_cti_file: Path | None = None
    """GenTL producer (.cti) of the GenICam cameras' vendor, for the harvesters backend."""
    genicam_packet_size: int | None = Field(
        None,
        ge=576,
        le=16384,
        description="GigE Vision stream packet size, bytes (~8000 with jumbo frames); None: "
        "Aravis negotiates the largest the path takes, a GenTL producer keeps its own",
    )
    trigger_line: str = Field("Line0", min_length=1, max_length=32, pattern=r"^[A-Za-z0-9_]+$")
    """GenICam TriggerSource of the hardware trigger."""

    @model_validator(mode="after")
    def _distinct_names(self) -> CameraRigSettings:
        if self.cameras[0].name == self.cameras[1].name:
            raise ValueError("cameras: the two cameras need distinct names")
        return self


class RsiSettings(_Section):
    """The robot link (SPEC Sec. 4). The controller-side files in ``hardware/rsi/kuka/`` must
    agree with these: ``listen_port`` = the ETHERNET configuration's ``PORT``, ``sen_type`` =
    ``SENTYPE``, ``correction`` = what its RECEIVE lists (``RKorr`` or ``AK``),
    ``correction_mode`` = ``RSI_ON``'s mode, ``timeout_cycles`` = ``Timeout``, and the
    total-correction limits inside its POSCORR / AXISCORR limits."""

    listen_host: str = "127.0.0.1"
    listen_port: int = Field(49152, ge=0, le=65535, description="0 = any free port")
    sen_type: str = Field("ImFree", min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_]+$")
    cycle_ms: Literal[4, 12] = 12
    correction: Literal["cartesian", "joint"] = Field(
        "cartesian",
        description="what the replies carry: cartesian = RKorr X..C (POSCORR / ST_PATHCORR), "
        "joint = AK A1..A6 (AXISCORR / ST_AXISCORR, the ROS-Industrial configuration)",
    )
    correction_mode: Literal["absolute", "relative"] = "absolute"
    peer: str | None = Field(
        None,
        description="the controller's address, IP or IP:PORT; datagrams from anywhere else are "
        "never answered. None: the first sender holds the session (the simulated rig)",
    )
    timeout_cycles: int = Field(
        100, ge=1, le=10000, description="the controller's Timeout: late replies before RSITimeout"
    )
    max_total_correction_mm: float = Field(400.0, gt=0.0, le=2000.0)
    max_total_correction_deg: float = Field(60.0, gt=0.0, le=360.0)
    # what the work zone needs from the home pose, joints tracked continuously (A4/A6 swing
    # far near the wrist singularity): A1 ±66°, A2 -53/+59°, A3 -110/+20°, A4 ±164°,
    # A5 -28/+79°, A6 -168/+185° (measured over 1300 random poses); rounded up with margin
    max_axis_correction_deg: tuple[float, float, float, float, float, float] = Field(
        (90.0, 90.0, 130.0, 190.0, 110.0, 200.0),
        description="joint mode: largest total AK correction per axis A1..A6 (AXISCORR limits)",
    )
    responder: Literal["process", "thread"] = Field(
        "process",
        description="live UDP responder: its own process (the default: it holds the cycle — a "
        "thread waits for the GIL behind vision and prediction and misses 4 ms deadlines, "
        "`juggler bench --section rsi`) or a thread of the app (enough for 12 ms on a quiet "
        "machine; no second process)",
    )
    realtime_priority: int | None = Field(
        10, ge=1, le=99, description="SCHED_FIFO priority asked for by the responder process"
    )

    @field_validator("peer")
    @classmethod
    def _peer_address(cls, value: str | None) -> str | None:
        if value is not None:
            parse_peer(value)
        return value

    @field_validator("max_axis_correction_deg")
    @classmethod
    def _positive_limits(cls, value: tuple[float, ...]) -> tuple[float, ...]:
        if not all(0.0 < v <= 360.0 for v in value):
            raise ValueError(f"every axis limit must be in (0, 360] deg, got {value}")
        return value

    @property
    def peer_address(self) -> tuple[str, int | None] | None:
        """``peer`` as (IP, port or None), or None."""
        return None if self.peer is None else parse_peer(self.peer)


def parse_peer(text: str) -> tuple[str, int | None]:
    """``"192.168.1.20"`` or ``"192.168.1.20:49152"`` → (IP, port or None); ValueError
    naming what is wrong. An IP, not a host name: the link compares datagram sources with it."""
    host, sep, port_text = text.strip().rpartition(":") if ":" in text else (text.strip(), "", "")
    try:
        ip = str(ipaddress.IPv4Address(host))
    except ValueError:
        raise ValueError(
            f"peer {text!r}: expected the controller's IPv4 address, optionally IP:PORT"
        ) from None
    if not sep:
        return ip, None
    if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
        raise ValueError(f"peer {text!r}: port must be an integer in 1..65535")
    return ip, int(port_text)


class RobotSettings(_Section):
    controller: Literal["sim", "kuka"] = "sim"
    rsi: RsiSettings = RsiSettings()
    tool_offset_m: float = Field(0.10, ge=0.0, le=0.5, description="flange to racket face")
    racket_radius_m: float = Field(0.08, gt=0.02, le=0.3)
    dead_time_s: float = Field(0.040, ge=0.0, le=0.5, description="simulated command dead time")
    dead_time_jitter_s: float = Field(0.005, ge=0.0, le=0.1)
    max_speed_m_s: float = Field(2.0, gt=0.0, le=7.5)
    max_accel_m_s2: float = Field(30.0, gt=0.0, le=200.0)
    max_angular_speed_deg_s: float = Field(400.0, gt=0.0, le=3000.0)
    path_variation_m: float = Field(0.0005, ge=0.0, le=0.01)


class WorkZoneSettings(_Section):
    home_m: Vec3 = (0.50, 0.00, 0.45)
    half_extent_x_m: float = Field(0.25, gt=0.0, le=0.5)
    half_extent_y_m: float = Field(0.25, gt=0.0, le=0.5)
    z_min_m: float = Field(0.30, ge=0.0, le=1.0)
    z_max_m: float = Field(0.70, ge=0.0, le=1.2)
    max_tilt_deg: float = Field(35.0, gt=0.0, le=80.0)

    @model_validator(mode="after")
    def _z_order(self) -> WorkZoneSettings:
        if not self.z_min_m < self.home_m[2] < self.z_max_m:
            raise ValueError(
                f"work_zone: need z_min_m < home_m[2] < z_max_m, got {self.z_min_m} < "
                f"{self.home_m[2]} < {self.z_max_m}"
            )
        return self


class ControllerSettings(_Section):
    impact_height_m: float = Field(0.45, ge=0.2, le=1.0, description="z_i of the impact plane")
    target_m: tuple[TargetX, TargetY] = Field((0.50, 0.00), description="impact target (x, y)")
    t0_s: float = Field(0.085, ge=0.0, le=0.5, description="command to maximum up-speed")
    delta_t_s: float = Field(0.10, ge=0.01, le=1.0, description="up-stroke hold before going down")
    delta_z_m: float = Field(0.05, ge=0.0, le=0.2, description="up-stroke length")
    # PID gains and the apex hold tuned in the batch simulation (15 throws × 40 bounces each,
    # all kept: kp 0.2-0.3 with apex 0.5-0.6 m; kp 0.6 or maximum impulse without the apex
    # hold sent most balls out of the work zone within 3 bounces)
    pid_kp: float = Field(0.2, ge=0.0, le=10.0, description="rad of tilt per m of impact error")
    pid_ki: float = Field(0.05, ge=0.0, le=10.0)
    pid_kd: float = Field(0.0, ge=0.0, le=10.0)
    converge_pos_std_m: float = Field(0.01, gt=0.0, le=1.0)
    converge_time_std_s: float = Field(0.01, gt=0.0, le=1.0)
    apex_height_m: float | None = Field(
        0.5, ge=0.05, le=2.0, description="apex hold above the impact plane; None = maximum impulse"
    )
    restitution: float = Field(0.87, ge=0.0, le=1.0, description="the controller's racket e_n")
    friction: float = Field(0.25, ge=0.0, le=2.0, description="the controller's racket μ")
    pid_limit_deg: float = Field(12.0, gt=0.0, le=45.0, description="largest PID tilt of the exit")


class PredictorSettings(_Section):
    kind: Literal["ukf", "linear"] = "ukf"
    measurement_std_m: float = Field(0.0015, gt=0.0, le=0.1)
    # defaults: the values `juggler evaluate predictors` tunes on the simulated throws
    linear_process_std: float = Field(16.0, ge=0.0, le=100.0, description="accel noise, m/s²")
    ukf_process_std: float = Field(0.3, ge=0.0, le=100.0, description="accel noise, m/s²")
    ukf_alpha: float = Field(0.5, ge=0.1, le=1.0)
    outlier_gate_sigma: float = Field(6.0, ge=2.0, le=100.0)
    # 0.04 s: impacts within 0.4 µm and 0.1 µs of a 1 ms-step reference (500 simulated throws)
    step_s: float = Field(0.04, ge=0.001, le=0.05, description="RK4 step for impact finding")


class SafetySettings(_Section):
    watchdog_s: float | None = Field(
        None,
        ge=0.01,
        le=10.0,
        description="sensor silence before a fault; None: derived per sensor from its period "
        "and measured p99 gap between arrivals (≥ 6 periods, ≥ 3 × the p99 gap, 0.25–1 s)",
    )
    home_tolerance_m: float = Field(
        0.03, gt=0.0, le=0.25, description="arming needs the racket this close to home"
    )
    home_tolerance_deg: float = Field(3.0, gt=0.0, le=30.0, description="... and this level")
    home_speed_m_s: float = Field(
        0.1, gt=0.0, le=0.5, description="speed of the operator's moves (home, move test)"
    )
    max_step_m: float = Field(0.03, gt=0.0, le=0.5, description="largest set-point step per cycle")
    max_step_deg: float = Field(5.0, gt=0.0, le=90.0)
    # 20°: passes 98 % of the largest Cartesian steps anywhere in the work zone and every
    # one away from the wrist singularity; stops the IK's jumps to another arm or wrist
    # configuration (50-270° in one step near the axis limits)
    max_joint_step_deg: float = Field(
        20.0, gt=0.0, le=180.0, description="largest change of any joint per set-point"
    )


# A host name (RFC 1123 labels) or an IPv4/IPv6 literal, as it appears in a Host header.
_HOST_NAME = r"^(\[?[0-9A-Fa-f:.]+\]?|[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*\.?)$"


class ServerSettings(_Section):
    runtime: Literal["process", "thread"] = Field(
        "process",
        description="where the real-time loop runs: its own process (shares no GIL with the web "
        "server, the 3D view and the telemetry: the live default) or a thread of the server",
    )
    runtime_nice: int = Field(
        -5, ge=-20, le=19, description="niceness asked for the runtime's process (root: < 0)"
    )
    runtime_realtime_priority: int | None = Field(
        5,
        ge=1,
        le=98,
        description="SCHED_FIFO priority asked for the runtime process, below the RSI "
        "responder's (robot.rsi.realtime_priority); None: its niceness only. Its threads block "
        "between frames, so they take the CPU only for the work of a frame",
    )
    runtime_switch_interval_s: float = Field(
        5e-4,
        ge=1e-4,
        le=0.05,
        description="the runtime process's GIL hand-over interval (Python's default 5 ms: a "
        "frame that arrives while a camera thread holds the GIL waits up to that long)",
    )
    host: str = "127.0.0.1"
    port: int = Field(8000, ge=0, le=65535)
    viser_port: int = Field(8080, ge=0, le=65535)
    token: SecretStr | None = None
    token_file: Path = Path("~/.config/juggler/token")
    allowed_hosts: tuple[Annotated[str, Field(max_length=253, pattern=_HOST_NAME)], ...] = Field(
        (),
        max_length=32,
        description="host names browsers may use besides the bind address (loopback binds: "
        "127.0.0.1, localhost, [::1]); requests naming any other Host or Origin are refused",
    )
    max_body_bytes: int = Field(
        64 * 1024, ge=1024, le=16 * 2**20, description="largest request body (JSON), bytes"
    )
    max_upload_bytes: int = Field(
        8 * 2**20, ge=64 * 1024, le=256 * 2**20, description="largest calibration image, bytes"
    )
    telemetry_hz: float = Field(30.0, gt=0.0, le=60.0)
    calibration_dir: Path = Field(
        Path("calibration"), description="uploaded calibration images and results"
    )


class RecordingSettings(_Section):
    dir: Path = Path("recordings")
    enabled: bool = True
    images: bool = False
    image_every: int = Field(6, ge=1, le=10_000, description="record every Nth camera frame")
    image_format: Literal["png", "jpeg"] = "png"
    image_queue: int = Field(16, ge=1, le=1000, description="images waiting to be encoded")
    keep_empty: bool = Field(False, description="keep runs in which no throw was tracked")
    flush_interval_s: float = Field(0.5, gt=0.0, le=0.5)
    queue_size: int = Field(20000, ge=100, le=10_000_000)


class SimSettings(_Section):
    seed: int = Field(0, ge=0)
    auto_throw: bool = Field(
        False, description="throw a random ball throw_interval_s after the last left play"
    )
    throw_interval_s: float = Field(5.0, ge=0.5, le=600.0)
    world_step_s: float = Field(0.001, gt=0.0, le=0.001, description="world integration step")
    coefficient_scatter: float = Field(0.03, ge=0.0, le=0.5, description="per-throw C_D/C_M spread")
    racket_restitution: float = Field(0.87, ge=0.0, le=1.0)
    racket_restitution_scatter: float = Field(0.02, ge=0.0, le=0.2)
    racket_friction: float = Field(0.25, ge=0.0, le=2.0)
    floor_restitution: float = Field(0.8, ge=0.0, le=1.0)
    frame_latency_s: float = Field(
        0.006,
        ge=0.0,
        le=0.1,
        description="batch runs: camera trigger → loop output (live-measured)",
    )


class Settings(_Section):
    ball: BallSettings = BallSettings()
    air: AirSettings = AirSettings()
    camera_rig: CameraRigSettings = CameraRigSettings()
    robot: RobotSettings = RobotSettings()
    work_zone: WorkZoneSettings = WorkZoneSettings()
    controller: ControllerSettings = ControllerSettings()
    predictor: PredictorSettings = PredictorSettings()
    safety: SafetySettings = SafetySettings()
    server: ServerSettings = ServerSettings()
    recordings: RecordingSettings = RecordingSettings()
    sim: SimSettings = SimSettings()

    @model_validator(mode="after")
    def _one_rig(self) -> Settings:
        sim_cameras = self.camera_rig.source == "sim"
        sim_robot = self.robot.controller == "sim"
        if sim_cameras != sim_robot:
            raise ValueError(
                "the simulated rig is one set of devices: camera_rig.source = 'sim' needs "
                "robot.controller = 'sim' and the other way round, got camera_rig.source = "
                f"{self.camera_rig.source!r}, robot.controller = {self.robot.controller!r}"
            )
        return self

    @property
    def simulated(self) -> bool:
        """True when every device is the simulated one (the default)."""
        return self.camera_rig.source == "sim" and self.robot.controller == "sim"

    @property
    def rig(self) -> Literal["simulated", "real"]:
        return "simulated" if self.simulated else "real"
