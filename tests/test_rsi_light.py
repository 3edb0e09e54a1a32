"""The responder process starts from a bare interpreter with numpy alone: what its main imports
loads none of numba, pydantic, scipy, OpenCV or the core algorithms (``core`` gives it only
``core.errors``), so it serves within a fraction of a second of ``start()``."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("numba", "pydantic", "scipy", "cv2")

# the child's own main, up to where it would wait for its UDP socket: its parent end closed,
# it finds no socket there and returns (``_responder_child.main``)
CHILD_IMPORTS = """
import os, socket, sys
from hardware.rsi import _responder_child, _shared
parent, child = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
parent.close()
argv = ["child", str(child.fileno()), str(_shared.create_fd()), "", str(os.getppid())]
assert _responder_child.main(argv) == 0
print(" ".join(sorted(sys.modules)))
"""


def _modules_after(code: str) -> set[str]:
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    return set(done.stdout.split())


def test_the_responder_child_imports_no_heavy_library_and_no_core_algorithm():
    loaded = _modules_after(CHILD_IMPORTS)
    assert "hardware.rsi._responder" in loaded and "numpy" in loaded  # it did import the link
    assert {m for m in loaded if m.split(".")[0] in HEAVY} == set()
    assert {m for m in loaded if m.split(".")[0] == "core"} == {"core", "core.errors"}


@pytest.mark.parametrize("module", ["core", "core.errors"])
def test_importing_core_or_its_errors_loads_nothing_heavy(module):
    loaded = _modules_after(f"import sys, {module}; print(' '.join(sys.modules))")
    assert {m for m in loaded if m.split(".")[0] in HEAVY + ("numpy",)} == set()
