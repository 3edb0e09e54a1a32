"""The robot link: KUKA RSI XML over UDP (SPEC Sec. 4) — codec, transports and the PC-side
responder, in a thread or in its own process.

Everything here loads with numpy alone: the responder process's bare interpreter imports this
package (``tests/test_rsi_light.py`` holds it to that). The dead-time experiment
(``hardware.rsi.experiment``) brings the kinematics and the simulated controller, and the
simulated controller is the simulator's (``hardware.sim.SimKukaController``).
"""

from ._codec import (
    KUKA_AXIS_SIGN,
    MAX_DATAGRAM_BYTES,
    RobFrame,
    RsiProtocolError,
    SenFrame,
    build_rob,
    build_sen,
    joints_from_kuka_deg,
    joints_to_kuka_deg,
    parse_rob,
    parse_sen,
    pose_from_mm_deg,
    pose_to_mm_deg,
)
from ._priority import raise_priority
from ._responder import RsiConfig, RsiCycle, RsiResponder, RsiStats
from ._responder_process import FrameRing, RsiResponderProcess, open_responder
from ._transport import Address, InProcessTransport, UdpTransport

__all__ = [
    "KUKA_AXIS_SIGN",
    "MAX_DATAGRAM_BYTES",
    "Address",
    "FrameRing",
    "InProcessTransport",
    "RobFrame",
    "RsiConfig",
    "RsiCycle",
    "RsiProtocolError",
    "RsiResponder",
    "RsiResponderProcess",
    "RsiStats",
    "SenFrame",
    "UdpTransport",
    "build_rob",
    "build_sen",
    "joints_from_kuka_deg",
    "joints_to_kuka_deg",
    "open_responder",
    "parse_rob",
    "parse_sen",
    "pose_from_mm_deg",
    "pose_to_mm_deg",
    "raise_priority",
]
