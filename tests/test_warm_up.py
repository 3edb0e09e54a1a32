"""The runtime's warm-up loads every compiled kernel a live run uses: a kernel compiled
mid-run holds the GIL for hundreds of ms, and the simulated robot and cameras fall silent
long enough to trip the watchdog. Run in a fresh interpreter (in this one, earlier tests
have loaded the kernels already)."""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _overloads() -> dict[str, int]:
    """Every numba dispatcher of the product's loaded modules: its loaded signatures."""
    from numba.core.registry import CPUDispatcher

    found = {}
    for name, mod in list(sys.modules.items()):
        if mod is None or name.split(".")[0] not in ("app", "core", "hardware"):
            continue
        for obj in list(vars(mod).values()):
            if isinstance(obj, CPUDispatcher):
                found[f"{obj.py_func.__module__}.{obj.py_func.__qualname__}"] = len(obj.overloads)
    return found


def _live_run() -> dict[str, object]:
    """Start the simulated rig, then what an operator does: the robot-to-camera tour, the
    move test, and a throw juggled. Returns the kernels loaded after the start."""
    from app.config import load_settings
    from app.runtime import Runtime
    from app.state import Mode
    from tests.test_devices import TOUR_SETTINGS

    rt = Runtime(load_settings(None, TOUR_SETTINGS))
    rt.start()
    try:
        before = _overloads()
        assert rt.wait_ready(30.0) == ()
        rt.robot_camera_tour(ball_placed=True, grid=(1, 1, 2))
        rt.move_test()
        rt.arm()
        deadline = time.monotonic() + 5.0
        while rt.mode is not Mode.WAITING and time.monotonic() < deadline:
            time.sleep(0.02)
        _, throw_id = rt.throw()
        deadline = time.monotonic() + 15.0
        while time.monotonic() < deadline:
            rec = rt.throw_record(throw_id)
            if rec is not None and (rec.bounces >= 2 or rec.ended_t is not None):
                break
            time.sleep(0.1)
        rec = rt.throw_record(throw_id)
        after = _overloads()
    finally:
        rt.stop()
    return {
        "new": sorted(k for k, n in after.items() if n > before.get(k, 0)),
        "compiled_while_running": rt.late_compiles.names,
        "bounces": None if rec is None else rec.bounces,
    }


def test_a_live_run_loads_no_kernel_after_the_warm_up():
    out = subprocess.run(
        [sys.executable, __file__],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["new"] == [], result
    assert result["compiled_while_running"] == [], result
    assert result["bounces"] is not None and result["bounces"] >= 1, result


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    print(json.dumps(_live_run()))
