"""Fixtures and helpers the tests share: seeded generators, the flight model, free ports, a
ready simulated rig, a recorded batch run; on a fresh checkout, the numba kernels compiled
on every core before the first test."""

import os
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from app.batch import BatchSim
from app.recording.writer import Recorder
from core.physics import FlightModel
from core.settings import RecordingSettings, Settings
from hardware.sim import reuse_rig_processes

ROOT = Path(__file__).resolve().parent.parent

# Each part compiles a share of the kernels into numba's cache, in its own process: on a fresh
# checkout the first test that builds a runtime otherwise compiles them all on one core (~45 s
# of the suite's time on the 2-core CI machine). What a part misses is compiled where it is
# first needed, as without this.
_WARM_PARTS = (
    "from app.loop import ControlLoop; from app.config import load_settings\n"
    "ControlLoop(load_settings(None, {}), link=None).warm_up()\n"
    "from app.evaluation.cluster import warm_kernels; warm_kernels()",
    # the simulated rig's kernels compile in its own process, the vision's here
    "from app.runtime import Runtime; from app.config import load_settings\n"
    "rt = Runtime(load_settings(None, {'robot.rsi.listen_port': 0, 'recordings.enabled': False}))\n"
    "rt.warm_up_devices()",
)


def _kernels_cached() -> bool:
    if os.environ.get("NUMBA_CACHE_DIR") or os.environ.get("NUMBA_DISABLE_JIT"):
        return True  # a cache elsewhere, or no compiling at all: nothing to do here
    return any((ROOT / "core").glob("**/__pycache__/*.nbi"))


def pytest_configure(config: pytest.Config) -> None:
    # the suite builds a runtime per test: a stopped simulated rig's process (seconds of
    # imports) serves the next test's rig, as one process may when it builds many
    reuse_rig_processes(True)


def pytest_sessionstart(session: pytest.Session) -> None:
    if _kernels_cached() or getattr(session.config, "workerinput", None) is not None:
        return
    t0 = time.monotonic()
    parts = [
        subprocess.Popen([sys.executable, "-c", code], cwd=ROOT, stdout=subprocess.DEVNULL)
        for code in _WARM_PARTS
    ]
    codes = [p.wait() for p in parts]
    # a failing part is no failure here: the tests that need its kernels show what is wrong
    print(
        f"\nnumba kernels compiled in {time.monotonic() - t0:.0f} s ({len(parts)} processes,"
        f" exit codes {codes})"
    )


@pytest.fixture
def no_rig_reuse():
    """The product's default for one test: a stopped simulated rig's process exits."""
    reuse_rig_processes(False)
    try:
        yield
    finally:
        reuse_rig_processes(True)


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
