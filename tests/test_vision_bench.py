"""The vision bench section: figures present and within the issue's goals (reduced size by
default; the full 2000-frame run is marked slow)."""

from __future__ import annotations

import pytest

from app.benchmarks import vision
from core.settings import Settings

KEYS = {
    "detect_full_us_median",
    "detect_roi_us_median",
    "stereo_frame_us_p50",
    "stereo_frame_us_p99",
    "triangulation_rms_mm",
    "misdetections",
    "frames",
}


def _check(result: dict, frames: int) -> None:
    assert KEYS <= result.keys()
    assert result["frames"] == frames
    assert result["misdetections"] == 0
    assert result["triangulation_rms_mm"] < 3.0
    assert result["missed"] < 0.05 * frames
    assert "misdetections" in vision.summary(result)  # timings are reported, never asserted


def test_quick_bench() -> None:
    _check(vision.run(Settings(), quick=True), 300)


@pytest.mark.slow
def test_full_bench() -> None:
    _check(vision.run(Settings(), quick=False), 2000)
