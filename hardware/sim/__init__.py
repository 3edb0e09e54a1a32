"""The simulated rig: world (ball, racket contact, floor; model or recorded flights), the KUKA
controller speaking RSI (``SimKukaController``), the fault plan they inject (``core.faults``,
re-exported), and the whole rig as one set of devices (``SimulatedRig``: world, cameras,
controller)."""

from core.faults import FaultPlan, FaultSpecError, parse_faults

from ._camera_stream import MjpegCameraServer
from ._controller import CommandRecord, ControllerStats, SimKukaController
from ._process import RigStatus, SimProcessError, SimulatedRigProcess, reuse_rig_processes
from ._rig import SimulatedRig
from ._world import (
    BallSnapshot,
    RacketHit,
    RacketPose,
    RacketTrack,
    SampledTrack,
    SimWorld,
    racket_face_at,
)

__all__ = [
    "BallSnapshot",
    "CommandRecord",
    "ControllerStats",
    "FaultPlan",
    "FaultSpecError",
    "MjpegCameraServer",
    "RacketHit",
    "RacketPose",
    "RacketTrack",
    "SampledTrack",
    "SimKukaController",
    "SimWorld",
    "RigStatus",
    "SimProcessError",
    "SimulatedRig",
    "SimulatedRigProcess",
    "parse_faults",
    "racket_face_at",
    "reuse_rig_processes",
]
