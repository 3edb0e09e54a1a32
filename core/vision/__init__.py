"""Stereo vision geometry and detection (paper Sec. III-A): camera model, undistortion,
ball detection, triangulation, and the calibration maths. Pure: arrays in, arrays out."""

from ._calibration import (
    CalibrationError,
    Intrinsics,
    RigPose,
    StereoExtrinsics,
    ball_on_racket_world,
    calibrate_intrinsics,
    calibrate_rig_to_world,
    calibrate_stereo,
    chessboard_points,
    find_chessboard,
    fit_rigid_transform,
    rig_from_parts,
    rig_in_left_frame,
)
from ._camera import PinholeCamera, StereoRig, camera_to_pixel, undistort_point
from ._detect import Blob, DetectorConfig, closest_blob, detect_ball, find_blobs, roi_around
from ._pipeline import StereoMeasurement, StereoPipeline
from ._triangulate import Triangulation, Triangulator, triangulate_dlt

__all__ = [
    "CalibrationError",
    "Intrinsics",
    "RigPose",
    "StereoExtrinsics",
    "ball_on_racket_world",
    "calibrate_intrinsics",
    "calibrate_rig_to_world",
    "calibrate_stereo",
    "chessboard_points",
    "find_chessboard",
    "fit_rigid_transform",
    "rig_from_parts",
    "rig_in_left_frame",
    "Blob",
    "DetectorConfig",
    "PinholeCamera",
    "StereoMeasurement",
    "StereoPipeline",
    "StereoRig",
    "Triangulation",
    "Triangulator",
    "closest_blob",
    "detect_ball",
    "find_blobs",
    "roi_around",
    "triangulate_dlt",
    "camera_to_pixel",
    "undistort_point",
]
