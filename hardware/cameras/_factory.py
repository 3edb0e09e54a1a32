"""Building the configured camera pair."""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

from core.settings import Settings

from ._frame import CameraError, CameraPair
from ._simulated import BallAt, SimulatedCameraPair


def open_camera_pair(
    settings: Settings,
    ball_at: BallAt | None = None,
    clock: Callable[[], float] = time.monotonic,
    rng: np.random.Generator | None = None,
) -> CameraPair | None:
    """The pair ``settings.camera_rig.source`` names (not started); None for ``"none"``."""
    rig = settings.camera_rig
    if rig.source == "none":
        return None
    if rig.source == "sim":
        if ball_at is None:
            raise CameraError("camera_rig.source = 'sim'", "needs the simulated world's ball_at(t)")
        rng = rng if rng is not None else np.random.default_rng(settings.sim.seed + 1)
        return SimulatedCameraPair(settings, rng, ball_at=ball_at, clock=clock)
    if rig.source == "opencv":
        from ._opencv import OpenCvCameraPair

        return OpenCvCameraPair(rig.devices, clock=clock, rig=rig)
    from ._genicam import GenICamCameraPair

    return GenICamCameraPair(rig, clock=clock)
