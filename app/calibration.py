"""Camera calibration files and the calibration steps the CLI and the dashboard run.

The calibration file (JSON) holds both cameras' intrinsics, distortion and world pose::

    {"format": "juggler-calibration", "version": 1, "image_size": [640, 480],
     "cameras": [{"name": "left", "K": [[...]], "dist": [k1, k2, p1, p2, k3],
                  "T_world_cam": [[...4x4...]], "rms_px": 0.1}, {...right...}],
     "stereo": {"rms_px": ..., "pairs": ..., "baseline_m": ...} | null,
     "robot": {"rms_m": ..., "samples": ...} | null}

``camera_rig.calibration_file`` points at it; ``settings_with_calibration`` folds it into
the settings so every ``StereoRig.from_settings`` sees the calibrated rig. Everything read
here (images, CSV, JSON) is checked and refused with a message naming the file and field.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from core.errors import LocatedError
from core.frames import abc_to_matrix, look_at, make_transform, matrix_to_abc, rot_x, rot_y
from core.settings import CameraSettings, Settings
from core.vision import (
    CalibrationError,
    DetectorConfig,
    Intrinsics,
    PinholeCamera,
    StereoRig,
    ball_on_racket_world,
    calibrate_intrinsics,
    calibrate_rig_to_world,
    calibrate_stereo,
    detect_ball,
    find_chessboard,
    rig_from_parts,
    rig_in_left_frame,
)

FloatArray = npt.NDArray[np.float64]
FORMAT = "juggler-calibration"
VERSION = 1
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".pgm")
ROBOT_COLUMNS = (
    "x_mm",
    "y_mm",
    "z_mm",
    "a_deg",
    "b_deg",
    "c_deg",
    "u_left",
    "v_left",
    "u_right",
    "v_right",
)


class CalibrationFileError(LocatedError, ValueError):
    """A calibration, image or sample file that cannot be used: ``where[, line n]: problem``
    (``where`` the file, or the field inside it, e.g. ``calibration file c.json.cameras[0].K``)."""

    AT = "{where}, line {at}"

    def __init__(self, where: str, problem: str, line: int | None = None) -> None:
        super().__init__(where, problem, line)
        self.line = line


# --- the file --------------------------------------------------------------------------


@dataclass(frozen=True)
class RigCalibration:
    """Both cameras as calibrated, plus the figures of the steps that produced them."""

    rig: StereoRig
    rms_px: tuple[float | None, float | None] = (None, None)
    stereo: Mapping[str, float] | None = None
    robot: Mapping[str, float] | None = None

    def to_json(self) -> dict[str, Any]:
        cams = []
        for cam, rms in zip(self.rig.cameras, self.rms_px, strict=True):
            cams.append(
                {
                    "name": cam.name,
                    "K": cam.K.tolist(),
                    "dist": [float(v) for v in cam.dist],
                    "T_world_cam": cam.T_world_cam.tolist(),
                    "rms_px": rms,
                }
            )
        left = self.rig.left
        return {
            "format": FORMAT,
            "version": VERSION,
            "image_size": [left.width, left.height],
            "cameras": cams,
            "stereo": None if self.stereo is None else dict(self.stereo),
            "robot": None if self.robot is None else dict(self.robot),
        }


def _matrix(value: Any, shape: tuple[int, ...], where: str) -> FloatArray:
    try:
        arr = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationFileError(where, f"expected numbers of shape {shape}") from None
    if arr.shape != shape:
        raise CalibrationFileError(where, f"expected shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationFileError(where, "contains NaN or infinity")
    return arr


def _camera_from_json(
    obj: Any, where: str, size: tuple[int, int]
) -> tuple[PinholeCamera, float | None]:
    if not isinstance(obj, dict):
        raise CalibrationFileError(where, "expected an object")
    name = obj.get("name")
    if not isinstance(name, str) or not 1 <= len(name) <= 32:
        raise CalibrationFileError(f"{where}.name", "expected a name of 1-32 characters")
    K = _matrix(obj.get("K"), (3, 3), f"{where}.K")
    if (
        K[0, 0] <= 0
        or K[1, 1] <= 0
        or K[0, 1] != 0
        or K[1, 0] != 0
        or not np.allclose(K[2], [0, 0, 1])
    ):
        raise CalibrationFileError(
            f"{where}.K", "expected [[fx,0,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0"
        )
    dist = _matrix(obj.get("dist"), (5,), f"{where}.dist")
    T = _matrix(obj.get("T_world_cam"), (4, 4), f"{where}.T_world_cam")
    R = T[:3, :3]
    if (
        not np.allclose(R.T @ R, np.eye(3), atol=1e-6)
        or np.linalg.det(R) < 0
        or not np.allclose(T[3], [0, 0, 0, 1])
    ):
        raise CalibrationFileError(
            f"{where}.T_world_cam", "not a rigid transform (rotation + translation)"
        )
    rms = obj.get("rms_px")
    if rms is not None and not isinstance(rms, int | float):
        raise CalibrationFileError(f"{where}.rms_px", "expected a number or null")
    return PinholeCamera(name, K, dist, T, size[0], size[1]), None if rms is None else float(rms)


def calibration_from_json(data: Any, where: str = "calibration") -> RigCalibration:
    """Validate a parsed calibration document."""
    if not isinstance(data, dict):
        raise CalibrationFileError(where, "expected a JSON object")
    if data.get("format") != FORMAT:
        raise CalibrationFileError(
            where, f"'format' must be {FORMAT!r}, got {data.get('format')!r}"
        )
    if data.get("version") != VERSION:
        raise CalibrationFileError(
            where, f"unsupported version {data.get('version')!r} (expected {VERSION})"
        )
    size = data.get("image_size")
    if not (
        isinstance(size, list)
        and len(size) == 2
        and all(isinstance(v, int) and 16 <= v <= 16384 for v in size)
    ):
        raise CalibrationFileError(f"{where}.image_size", "expected [width, height] in pixels")
    cams = data.get("cameras")
    if not isinstance(cams, list) or len(cams) != 2:
        raise CalibrationFileError(f"{where}.cameras", "expected a list of two cameras")
    (left, rms_l), (right, rms_r) = (
        _camera_from_json(c, f"{where}.cameras[{i}]", (size[0], size[1]))
        for i, c in enumerate(cams)
    )
    if left.name == right.name:
        raise CalibrationFileError(f"{where}.cameras", "the two cameras need distinct names")
    sections = {}
    for key in ("stereo", "robot"):
        sec = data.get(key)
        if sec is not None and not (
            isinstance(sec, dict) and all(isinstance(v, int | float) for v in sec.values())
        ):
            raise CalibrationFileError(f"{where}.{key}", "expected an object of numbers or null")
        sections[key] = sec
    return RigCalibration(
        StereoRig(left, right), (rms_l, rms_r), sections["stereo"], sections["robot"]
    )


def load_calibration(path: str | Path) -> RigCalibration:
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise CalibrationFileError(f"calibration file {path}", "not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationFileError(f"calibration file {path}", f"cannot be read: {exc}") from None
    except json.JSONDecodeError as exc:
        raise CalibrationFileError(f"calibration file {path}", f"not valid JSON: {exc}") from None
    return calibration_from_json(data, f"calibration file {path}")


def save_calibration(path: str | Path, calibration: RigCalibration) -> Path:
    """Write atomically (a reader never sees half a file)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(calibration.to_json(), indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)
    return path


def _camera_settings(cam: PinholeCamera, old: CameraSettings) -> CameraSettings:
    """A calibrated camera as settings: position + look-at + roll reproduce its rotation."""
    T = cam.T_world_cam
    position = T[:3, 3]
    target = position + T[:3, 2]
    R0 = look_at(position, target, 0.0)[:3, :3]
    M = R0.T @ T[:3, :3]  # a pure roll about the optical axis
    roll = math.degrees(math.atan2(M[1, 0], M[0, 0]))
    K = cam.K
    return old.model_copy(
        update={
            "name": cam.name,
            "fx": float(K[0, 0]),
            "fy": float(K[1, 1]),
            "cx": float(K[0, 2]),
            "cy": float(K[1, 2]),
            "distortion": tuple(float(v) for v in cam.dist),
            "position_m": tuple(float(v) for v in position),
            "look_at_m": tuple(float(v) for v in target),
            "roll_deg": roll,
        }
    )


def settings_with_calibration(
    settings: Settings, calibration: RigCalibration | None = None
) -> Settings:
    """The settings with the cameras replaced by the calibration (the file the settings
    point at unless one is given); unchanged when there is none."""
    rig_s = settings.camera_rig
    if calibration is None:
        if rig_s.calibration_file is None:
            return settings
        calibration = load_calibration(rig_s.calibration_file.expanduser())
    left = calibration.rig.left
    if (left.width, left.height) != (rig_s.width, rig_s.height):
        raise CalibrationFileError(
            "calibration",
            f"for {left.width}x{left.height} images, the cameras deliver "
            f"{rig_s.width}x{rig_s.height} (camera_rig.width/height)",
        )
    cams = tuple(
        _camera_settings(c, o) for c, o in zip(calibration.rig.cameras, rig_s.cameras, strict=True)
    )
    return settings.model_copy(update={"camera_rig": rig_s.model_copy(update={"cameras": cams})})


def current_calibration(settings: Settings, path: Path | None = None) -> RigCalibration:
    """The file at ``path`` (or the settings' file) if it exists, else the settings' rig."""
    path = path if path is not None else settings.camera_rig.calibration_file
    if path is not None and Path(path).expanduser().exists():
        return load_calibration(Path(path).expanduser())
    return RigCalibration(StereoRig.from_settings(settings.camera_rig))


# --- images and samples ----------------------------------------------------------------


def image_paths(items: Sequence[str | Path]) -> list[Path]:
    """Files as given, directories expanded to their images (sorted)."""
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            out += sorted(q for q in p.iterdir() if q.suffix.lower() in IMAGE_SUFFIXES)
        elif p.is_file():
            out.append(p)
        else:
            raise CalibrationFileError(f"image {p}", "no such file or directory")
    return out


def load_image(path: Path, size: tuple[int, int]) -> npt.NDArray[np.uint8]:
    """A mono8 image of ``size = (width, height)``."""
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise CalibrationFileError(
            f"image {path}", "not an image OpenCV can read (PNG, JPEG, BMP, TIFF, PGM)"
        )
    if (img.shape[1], img.shape[0]) != size:
        raise CalibrationFileError(
            f"image {path}", f"{img.shape[1]}x{img.shape[0]}, expected {size[0]}x{size[1]}"
        )
    return img


def _corners(paths: Sequence[Path], pattern: tuple[int, int], size: tuple[int, int]):
    found: list[FloatArray | None] = []
    for p in paths:
        found.append(find_chessboard(load_image(p, size), pattern))
    return found


def _intrinsics_dict(name: str, intr: Intrinsics, used: int, rejected: list[str]) -> dict[str, Any]:
    K = intr.K
    return {
        "camera": name,
        "fx": float(K[0, 0]),
        "fy": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "distortion": [float(v) for v in intr.dist],
        "rms_px": intr.rms_px,
        "views": used,
        "rejected": rejected,
    }


def calibrate_camera_images(
    calibration: RigCalibration,
    camera: str,
    paths: Sequence[Path],
    pattern: tuple[int, int],
    square_m: float,
) -> tuple[RigCalibration, dict[str, Any]]:
    """Intrinsics of one camera from its chessboard images; its pose is kept."""
    names = [c.name for c in calibration.rig.cameras]
    if camera not in names:
        raise CalibrationFileError(f"camera {camera!r}", f"expected one of {', '.join(names)}")
    idx = names.index(camera)
    cam = calibration.rig.cameras[idx]
    size = (cam.width, cam.height)
    corners = _corners(paths, pattern, size)
    used = [c for c in corners if c is not None]
    rejected = [str(p) for p, c in zip(paths, corners, strict=True) if c is None]
    intr = calibrate_intrinsics(used, pattern, square_m, size)
    new_cam = cam.replace(K=intr.K, dist=intr.dist)
    cams = list(calibration.rig.cameras)
    cams[idx] = new_cam
    rms = list(calibration.rms_px)
    rms[idx] = intr.rms_px
    out = RigCalibration(
        StereoRig(cams[0], cams[1]), (rms[0], rms[1]), calibration.stereo, calibration.robot
    )
    return out, _intrinsics_dict(camera, intr, len(used), rejected)


def calibrate_stereo_images(
    calibration: RigCalibration,
    left_paths: Sequence[Path],
    right_paths: Sequence[Path],
    pattern: tuple[int, int],
    square_m: float,
) -> tuple[RigCalibration, dict[str, Any]]:
    """Both cameras' intrinsics and their relative pose from simultaneous views (the
    i-th left and right images show the same board pose). The left camera keeps its world
    pose; the right one is placed by the stereo result (``calibrate robot`` then moves both)."""
    if len(left_paths) != len(right_paths):
        raise CalibrationFileError(
            "stereo",
            f"{len(left_paths)} left and {len(right_paths)} right images; they must pair up",
        )
    left, right = calibration.rig.cameras
    size = (left.width, left.height)
    cl, cr = _corners(left_paths, pattern, size), _corners(right_paths, pattern, size)
    both = [(a, b) for a, b in zip(cl, cr, strict=True) if a is not None and b is not None]
    rejected = [
        f"{p} + {q}"
        for p, q, a, b in zip(left_paths, right_paths, cl, cr, strict=True)
        if a is None or b is None
    ]
    if len(both) < 3:
        raise CalibrationError(
            "stereo", f"the board was found in both images of only {len(both)} pairs (need 3)"
        )
    # each camera's intrinsics from every view it found the board in, then refined jointly
    il = calibrate_intrinsics([c for c in cl if c is not None], pattern, square_m, size)
    ir = calibrate_intrinsics([c for c in cr if c is not None], pattern, square_m, size)
    st = calibrate_stereo([a for a, _ in both], [b for _, b in both], pattern, square_m, il, ir)
    rig = rig_from_parts(
        left.replace(K=st.left.K, dist=st.left.dist),
        right.replace(K=st.right.K, dist=st.right.dist),
        st.T_right_left,
        left.T_world_cam,
    )
    stereo = {"rms_px": st.rms_px, "pairs": float(st.pairs), "baseline_m": st.baseline_m}
    out = RigCalibration(rig, (st.rms_px, st.rms_px), stereo, None)
    summary = {
        "cameras": [
            _intrinsics_dict(left.name, st.left, len(both), []),
            _intrinsics_dict(right.name, st.right, len(both), []),
        ],
        "stereo": stereo,
        "rejected": rejected,
    }
    return out, summary


@dataclass(frozen=True)
class RobotSamples:
    """Ball-on-racket samples: racket poses ``T_world_racket`` (N, 4, 4) and the ball's
    pixel centres (N, 2) in each camera."""

    T_world_racket: FloatArray
    px_left: FloatArray
    px_right: FloatArray


def load_robot_samples(path: str | Path) -> RobotSamples:
    """CSV with a header ``x_mm,y_mm,z_mm,a_deg,b_deg,c_deg,u_left,v_left,u_right,v_right``:
    the robot's racket pose (KUKA mm/deg, as in RIst) and the ball's pixel centres."""
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except FileNotFoundError:
        raise CalibrationFileError(f"samples file {path}", "not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationFileError(f"samples file {path}", f"cannot be read: {exc}") from None
    if not rows or tuple(h.strip() for h in rows[0]) != ROBOT_COLUMNS:
        raise CalibrationFileError(
            f"samples file {path}", f"header must be {','.join(ROBOT_COLUMNS)}"
        )
    values = []
    for n, row in enumerate(rows[1:], start=2):
        if not row:
            continue
        if len(row) != len(ROBOT_COLUMNS):
            raise CalibrationFileError(
                f"samples file {path}", f"expected {len(ROBOT_COLUMNS)} values, got {len(row)}", n
            )
        try:
            vals = [float(v) for v in row]
        except ValueError:
            raise CalibrationFileError(
                f"samples file {path}", "not all values are numbers", n
            ) from None
        if not all(math.isfinite(v) for v in vals):
            raise CalibrationFileError(f"samples file {path}", "NaN or infinity", n)
        values.append(vals)
    if len(values) < 3:
        raise CalibrationFileError(
            f"samples file {path}", f"need at least 3 samples, got {len(values)}"
        )
    arr = np.array(values)
    T = np.array([make_transform(abc_to_matrix(*np.deg2rad(v[3:6])), v[0:3] / 1000.0) for v in arr])
    return RobotSamples(T, arr[:, 6:8], arr[:, 8:10])


def calibrate_robot_samples(
    calibration: RigCalibration, samples: RobotSamples, ball_radius_m: float
) -> tuple[RigCalibration, dict[str, Any]]:
    """Both cameras' world poses from the ball on the racket at known robot poses."""
    left, right = calibration.rig.cameras
    T_right_left = calibration.rig.T_right_left
    pose = calibrate_rig_to_world(
        rig_in_left_frame(left, right, T_right_left),
        samples.px_left,
        samples.px_right,
        ball_on_racket_world(samples.T_world_racket, ball_radius_m),
    )
    rig = rig_from_parts(left, right, T_right_left, pose.T_world_left)
    robot = {"rms_m": pose.rms_m, "samples": float(pose.samples)}
    out = RigCalibration(rig, calibration.rms_px, calibration.stereo, robot)
    return out, {"robot": robot, "T_world_left": pose.T_world_left.tolist()}


# --- the dashboard's entry points -------------------------------------------------------


def calibrate_from_images(
    settings: Settings,
    by_camera: Mapping[str, Sequence[Path]],
    board: tuple[int, int, float],
    base: Path,
) -> dict[str, Any]:
    """Dashboard job: intrinsics of every camera with images, and the stereo pose when both
    cameras have the same number of images (paired in upload order, i.e. file time).
    The result carries the whole calibration for ``apply_calibration``."""
    cols, rows, square = board
    pattern = (int(cols), int(rows))
    calib = current_calibration(settings)
    ordered = {
        name: sorted((Path(p) for p in paths), key=lambda p: (p.stat().st_mtime_ns, p.name))
        for name, paths in by_camera.items()
        if paths
    }
    names = [c.name for c in calib.rig.cameras]
    result: dict[str, Any] = {"cameras": [], "stereo": None}
    if all(len(ordered.get(n, [])) >= 3 for n in names) and len(ordered[names[0]]) == len(
        ordered[names[1]]
    ):
        calib, summary = calibrate_stereo_images(
            calib, ordered[names[0]], ordered[names[1]], pattern, square
        )
        result.update(
            cameras=summary["cameras"], stereo=summary["stereo"], rejected=summary["rejected"]
        )
        result["baseline_m"] = summary["stereo"]["baseline_m"]
    else:
        for name in names:
            if len(ordered.get(name, [])) >= 3:
                calib, summary = calibrate_camera_images(
                    calib, name, ordered[name], pattern, square
                )
                result["cameras"].append(summary)
        if not result["cameras"]:
            raise CalibrationError("intrinsics", "need at least 3 chessboard images of one camera")
    result["calibration"] = calib.to_json()
    return result


def apply_calibration(settings: Settings, result: Mapping[str, Any], base: Path) -> Path:
    """Write a finished dashboard calibration to the settings' calibration file (or
    ``base/calibration.json`` when the settings name none); returns the path."""
    calib = calibration_from_json(result.get("calibration"), "calibration result")
    target = settings.camera_rig.calibration_file
    path = Path(target).expanduser() if target is not None else Path(base) / "calibration.json"
    return save_calibration(path, calib)


# --- a rendered calibration set (the simulated rig) ------------------------------------


def render_calibration_set(
    settings: Settings,
    out: Path,
    views: int = 12,
    seed: int = 0,
    pattern: tuple[int, int] = (9, 6),
    square_m: float = 0.08,
) -> dict[str, Any]:
    """Chessboard image pairs and ball-on-racket samples as the simulated cameras see them:
    ``out/left/NN.png``, ``out/right/NN.png``, ``out/robot_samples.csv``."""
    from hardware.cameras import SimulatedCameraPair, random_board_poses, render_chessboard

    rng = np.random.default_rng(seed)
    rig = StereoRig.from_settings(settings.camera_rig)
    (out / "left").mkdir(parents=True, exist_ok=True)
    (out / "right").mkdir(parents=True, exist_ok=True)
    poses = random_board_poses(
        rig.cameras, pattern, square_m, views, rng, depth_m=(0.9, 1.8), max_tilt_deg=50.0
    )
    for k, T in enumerate(poses):
        for cam in rig.cameras:
            img = render_chessboard(cam, T, pattern, square_m, rng, supersample=3)
            cv2.imwrite(str(out / cam.name / f"{k:02d}.png"), img)
    pair = SimulatedCameraPair(settings, rng, rig=rig)
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    zone = settings.work_zone
    rows = []
    while len(rows) < max(views, 6):
        p = np.array(zone.home_m) + rng.uniform(-1, 1, 3) * [
            zone.half_extent_x_m,
            zone.half_extent_y_m,
            0.0,
        ]
        p[2] = rng.uniform(zone.z_min_m, zone.z_max_m)
        R = rot_y(rng.uniform(-0.3, 0.3)) @ rot_x(rng.uniform(-0.3, 0.3))
        T = make_transform(R, p)
        ball = ball_on_racket_world(T[None], settings.ball.radius_m)[0]
        frame = pair.render(0.0, np.concatenate([ball, np.zeros(6)]))
        blobs = [detect_ball(img, cfg) for img in frame.images]
        if any(b is None for b in blobs):
            continue
        a, b, c = np.rad2deg(matrix_to_abc(R))
        rows.append([*(p * 1000.0), a, b, c, *blobs[0].centre_px, *blobs[1].centre_px])
    with (out / "robot_samples.csv").open("w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(ROBOT_COLUMNS)
        w.writerows([[f"{v:.6f}" for v in r] for r in rows])
    return {
        "views": len(poses),
        "robot_samples": len(rows),
        "pattern": list(pattern),
        "square_m": square_m,
    }
