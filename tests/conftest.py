import socket
import time

import numpy as np
import pytest

from core.physics import FlightModel
from core.settings import Settings


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(0)


@pytest.fixture
def model() -> FlightModel:
    return FlightModel.from_settings(Settings().ball, Settings().air)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def port_is_free(port: int) -> bool:
    """True when nothing listens on the port (TIME_WAIT leftovers don't count)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def make_ready(runtime, timeout: float = 15.0) -> None:
    """Bring a simulated-rig runtime to where arming is allowed, as an operator would: reset a
    fault or e-stop, bring the racket home when it stands away, wait for the link and frames.
    Ready means ready twice, 0.3 s apart: a racket just disarmed still runs out to its last
    set-point and can leave the home tolerance after a first look."""
    if runtime.mode.value in ("e-stopped", "fault"):
        runtime.reset()
    if runtime.mode.value not in ("disarmed", "commissioning"):
        runtime.disarm()
    deadline = time.monotonic() + timeout
    blockers: tuple[str, ...] = ("not looked",)
    while time.monotonic() < deadline:
        blockers = runtime.wait_ready(min(3.0, max(0.0, deadline - time.monotonic())))
        if not blockers:
            time.sleep(0.3)
            blockers = runtime.wait_ready(0.0)
            if not blockers:
                return
        if runtime.mode.value == "disarmed" and any("from home" in b for b in blockers):
            runtime.home()
    assert blockers == (), blockers
