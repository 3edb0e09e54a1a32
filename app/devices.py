"""The devices a runtime is built from, chosen by the settings: the robot link, the camera pair,
and — on the simulated rig only — the simulated world behind them.

    robot.controller = "sim",  camera_rig.source = "sim"        → the simulated rig (default)
    robot.controller = "kuka", camera_rig.source = "opencv"     → a real controller and cameras
                                               | "genicam" | "none" (the link alone)

Either way the runtime meets the robot only through the RSI responder (UDP) and the cameras only
through a ``CameraPair``: the simulated rig's controller is a UDP client of the same responder a
KR C4 would talk to, and its cameras deliver frames as real ones do. The simulated rig runs in
its own process (``hardware.sim.SimulatedRigProcess``): like real devices it spends none of
the runtime's interpreter.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from core.errors import LocatedError
from core.settings import Settings
from hardware.cameras import CameraError, CameraPair, open_camera_pair
from hardware.rsi import RsiResponder, RsiResponderProcess, open_responder
from hardware.sim import SimulatedRigProcess


class DeviceError(LocatedError, RuntimeError):
    """A device that cannot be used: ``device: problem``, one line that names the setting to
    check (``device``: ``cameras``, ``RSI``, ``the runtime's process``)."""


@dataclass
class Devices:
    link: RsiResponder | RsiResponderProcess
    cameras: CameraPair | None
    sim: SimulatedRigProcess | None  # the simulated rig's process behind them, if simulated


def open_devices(settings: Settings, clock: Callable[[], float]) -> Devices:
    """Build (not start) the devices ``settings`` names; ``DeviceError`` when misconfigured."""
    if settings.simulated:
        sim = SimulatedRigProcess(settings, clock)
        return Devices(open_responder(_pinned_to_loopback(settings)), sim.cameras, sim)
    try:
        cameras = open_camera_pair(settings, clock=clock)
    except CameraError as exc:
        raise DeviceError("cameras", str(exc)) from None
    return Devices(open_responder(settings), cameras, None)


def _pinned_to_loopback(settings: Settings) -> Settings:
    """The simulated rig's controller sends from 127.0.0.1: the link answers nobody else (a
    ``robot.rsi.peer`` already set is kept)."""
    rsi = settings.robot.rsi
    if rsi.peer is not None:
        return settings
    robot = settings.robot.model_copy(update={"rsi": rsi.model_copy(update={"peer": "127.0.0.1"})})
    return settings.model_copy(update={"robot": robot})
