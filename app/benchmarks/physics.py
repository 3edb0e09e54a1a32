"""Impact finder accuracy against ``solve_ivp`` and its speed on 19 states (sigma points)."""

from __future__ import annotations

import time

import numpy as np
from tqdm import tqdm

from core.physics import FlightModel, find_impacts, reference_impact
from core.settings import Settings
from core.throws import sample_throw

REFERENCE_RTOL = 1e-12
SCIPY_TIMING = {"method": "DOP853", "rtol": 1e-8, "atol": 1e-10}


def _random_states(rng: np.random.Generator, model: FlightModel, n: int, z_i: float) -> np.ndarray:
    states = []
    for _ in range(n):
        th = sample_throw(rng, model, np.array([0.5, 0.0]), z_i)
        s = th.state
        # any spin direction, up to 30 rev/s, not just the throwers' habits
        axis = rng.normal(size=3)
        s[6:9] = axis / np.linalg.norm(axis) * rng.uniform(0.0, 30.0) * 2 * np.pi
        states.append(s)
    return np.array(states)


def run(settings: Settings, quick: bool = False) -> dict:
    rng = np.random.default_rng(settings.sim.seed)
    model = FlightModel.from_settings(settings.ball, settings.air)
    z_i = settings.controller.impact_height_m
    h = settings.predictor.step_s
    n = 200 if quick else 1000
    states = _random_states(rng, model, n, z_i)
    ours = find_impacts(states, z_i, model, h=h)
    pos_err, time_err, compared = [], [], 0
    for k in tqdm(range(n), desc="physics: vs solve_ivp", leave=False):
        ref = reference_impact(states[k], z_i, model, rtol=REFERENCE_RTOL, atol=1e-12)
        if ref is None or not ours.found[k]:
            if (ref is None) != (not ours.found[k]):
                pos_err.append(np.inf)
            continue
        compared += 1
        pos_err.append(float(np.linalg.norm(ours.states[k, :3] - ref[1][:3])))
        time_err.append(abs(float(ours.dt[k]) - ref[0]))

    sigma = states[0] + rng.normal(0.0, 0.01, size=(19, 9))
    find_impacts(sigma, z_i, model, h=h)  # warm (compiled already)
    ours_us = []
    for _ in range(300 if quick else 2000):
        t0 = time.perf_counter()
        find_impacts(sigma, z_i, model, h=h)
        ours_us.append((time.perf_counter() - t0) * 1e6)
    scipy_us = []
    for _ in range(5 if quick else 30):
        t0 = time.perf_counter()
        for row in sigma:
            reference_impact(row, z_i, model, **SCIPY_TIMING)
        scipy_us.append((time.perf_counter() - t0) * 1e6)
    return {
        "throws": n,
        "compared": compared,
        "step_s": h,
        "impact_error_max_m": float(max(pos_err)),
        "impact_time_error_max_s": float(max(time_err)),
        "impact_19_us_median": float(np.median(ours_us)),
        "impact_19_scipy_us_median": float(np.median(scipy_us)),
        "scipy_timing_solver": SCIPY_TIMING,
        "reference_solver": {"method": "DOP853", "rtol": REFERENCE_RTOL, "atol": 1e-12},
    }


def summary(result: dict) -> str:
    return (
        f"physics: max impact error {result['impact_error_max_m'] * 1e3:.2e} mm, "
        f"{result['impact_time_error_max_s'] * 1e6:.2e} µs over {result['throws']} throws; "
        f"19 states in {result['impact_19_us_median']:.1f} µs "
        f"(scipy {result['impact_19_scipy_us_median']:.0f} µs)"
    )
