"""Fixtures and helpers the tests share: seeded generators, the flight model, free ports, a
ready simulated rig, a recorded batch run."""

import socket
import time
from pathlib import Path

import numpy as np
import pytest

from app.batch import BatchSim
from app.recording.writer import Recorder
from core.physics import FlightModel
from core.settings import RecordingSettings, Settings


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


def record_batch_run(folder: Path, seed: int, until_s: float, label: str) -> Recorder:
    """One throw on the batch simulator, armed at the start, recorded by the real recorder
    into ``folder`` as one finished run (``label`` in its metadata); the recorder, stopped,
    for its statistics."""
    settings = Settings()
    rec = Recorder(RecordingSettings(dir=folder), settings)
    rec.start()
    try:
        rec.begin_run({"test": label})
        sim = BatchSim(settings, seed=seed, recorder=rec)
        try:
            sim.loop.arm(sim.t)
            sim.run_until(0.5)
            sim.throw()
            sim.run_until(until_s)
        finally:
            sim.close()
        rec.end_run()
    finally:
        rec.stop()
    return rec
