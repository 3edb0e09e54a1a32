"""Vision speed and accuracy on rendered frames of real throws, distractors on.

Throws come from the human thrower model and fly under the drag + Magnus model; every
60 Hz trigger is rendered by the simulated cameras and measured by the same pipeline the
real-time loop runs. The hint is what a tracker has: the last two measurements
extrapolated at constant velocity (none for a throw's first frame: full-frame search).
"""

from __future__ import annotations

import copy
import os
import time

import numpy as np
from tqdm import tqdm

from core.physics import FlightModel, propagate
from core.settings import Settings
from core.throws import sample_throw
from core.vision import DetectorConfig, StereoPipeline, detect_ball
from hardware.cameras import SimulatedCameraPair

# a chosen centre this far from the true projection is another blob, not noise
WRONG_BLOB_PX = 3.0


def _us(t0: int) -> float:
    return (time.perf_counter_ns() - t0) / 1000.0


def run(settings: Settings, quick: bool = False) -> dict:
    rig_s = settings.camera_rig.model_copy(update={"distractors": True})
    s = settings.model_copy(update={"camera_rig": rig_s})
    rng = np.random.default_rng(s.sim.seed)
    pair = SimulatedCameraPair(s, rng)
    rig = pair.rig
    pipe = StereoPipeline(rig, rig_s, s.ball.radius_m)
    cfg = DetectorConfig.from_settings(rig_s)
    model = FlightModel.from_settings(s.ball, s.air)
    z_i = s.controller.impact_height_m
    period = 1.0 / rig_s.rate_hz
    n_frames = 300 if quick else 2000

    # load the compiled kernels before timing anything
    warm = pair.render(0.0, np.array([1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]))
    pipe.process(warm.left, warm.right, np.array([1.0, 0.0, 1.0]))
    pipe.process(warm.left, warm.right, None)
    pipe.reset()

    full_us, roi_us, stereo_us, stereo_best_us, pixel_us, errors = [], [], [], [], [], []
    render_us = []
    load_before = os.getloadavg()[0]
    misdetections = missed = throws = frames = 0
    bar = tqdm(total=n_frames, desc="vision: rendered frames", leave=False)
    while frames < n_frames:
        state = sample_throw(rng, model, np.array(s.controller.target_m), z_i).state
        throws += 1
        pipe.reset()
        history: list[tuple[float, np.ndarray]] = []
        t = 0.0
        while (state[2] > z_i or state[5] > 0.0) and frames < n_frames:
            t0 = time.perf_counter_ns()
            frame = pair.render(t, state)
            render_us.append(_us(t0))
            before = copy.copy(pipe)  # for the repeats: same remembered pixels
            truth_px = rig.project(state[None, :3])[:, 0]
            hint = None
            if len(history) >= 2:
                (t1, p1), (t2, p2) = history[-2], history[-1]
                hint = p2 + (p2 - p1) / (t2 - t1) * (t - t2)
            t0 = time.perf_counter_ns()
            m = pipe.process(frame.left, frame.right, hint)
            stereo_us.append(_us(t0))
            # the same frame twice more (same state: the pipeline keeps only the last pixel):
            # the best of three shows the code's cost without other processes' preemption
            best = stereo_us[-1]
            for _ in range(2):
                twin = copy.copy(before)
                t0 = time.perf_counter_ns()
                twin.process(frame.left, frame.right, hint)
                best = min(best, _us(t0))
            stereo_best_us.append(best)

            t0 = time.perf_counter_ns()
            detect_ball(frame.left, cfg, None)
            full_us.append(_us(t0))
            roi_hint = truth_px[0] if hint is None else rig.left.project(hint[None, :])[0]
            t0 = time.perf_counter_ns()
            detect_ball(frame.left, cfg, roi_hint)
            roi_us.append(_us(t0))
            t0 = time.perf_counter_ns()
            pipe.from_pixels(truth_px[0], truth_px[1])
            pixel_us.append(_us(t0))

            if m is None:
                missed += 1
            else:
                off = max(
                    float(np.linalg.norm(m.px_left - truth_px[0])),
                    float(np.linalg.norm(m.px_right - truth_px[1])),
                )
                if off > WRONG_BLOB_PX:
                    misdetections += 1
                errors.append(float(np.linalg.norm(m.p_world - state[:3])))
                history.append((t, m.p_world))
            state = propagate(state, period, model, h=period / 2)
            t += period
            frames += 1
            bar.update()
    bar.close()
    err = np.array(errors)
    return {
        "detect_full_us_median": float(np.median(full_us)),
        "detect_roi_us_median": float(np.median(roi_us)),
        "stereo_frame_us_p50": float(np.percentile(stereo_us, 50)),
        "stereo_frame_us_p99": float(np.percentile(stereo_us, 99)),
        "stereo_frame_us_p99_best_of_3": float(np.percentile(stereo_best_us, 99)),
        "load_average": float(max(load_before, os.getloadavg()[0])),
        "from_pixels_us_median": float(np.median(pixel_us)),
        # the simulated pair rendering both images of a trigger (batch sim's camera cost)
        "render_pair_us_median": float(np.median(render_us)),
        "triangulation_rms_mm": float(1000.0 * np.sqrt(np.mean(err**2)))
        if len(err)
        else float("nan"),
        "triangulation_max_mm": float(1000.0 * err.max()) if len(err) else float("nan"),
        "triangulation_p99_mm": float(1000.0 * np.percentile(err, 99))
        if len(err)
        else float("nan"),
        "errors_over_5mm": int(np.count_nonzero(err > 5e-3)),
        "misdetections": int(misdetections),
        "missed": int(missed),
        "frames": int(frames),
        "throws": int(throws),
        "distractors": True,
    }


def summary(result: dict) -> str:
    r = result
    return (
        f"vision: {r['frames']} frames of {r['throws']} throws (distractors on): detect full "
        f"{r['detect_full_us_median']:.0f} µs, ROI {r['detect_roi_us_median']:.0f} µs, stereo frame "
        f"p50 {r['stereo_frame_us_p50']:.0f} / p99 {r['stereo_frame_us_p99']:.0f} µs (best of 3: "
        f"{r['stereo_frame_us_p99_best_of_3']:.0f} µs, load {r['load_average']:.1f}); triangulation "
        f"RMS {r['triangulation_rms_mm']:.2f} mm (p99 {r['triangulation_p99_mm']:.2f}, max "
        f"{r['triangulation_max_mm']:.2f}, {r['errors_over_5mm']} over 5 mm); "
        f"{r['misdetections']} misdetections, {r['missed']} frames without a measurement; "
        f"rendering a trigger's two images {r['render_pair_us_median']:.0f} µs"
    )
