"""Human thrower model (SPEC Sec. 5): 14 styles, each with its own mean and spread.

A throw is aimed like a practised human: the release state is solved (by shooting with
the flight model) to reach a landing point scattered about the target at the impact
height after the style's flight time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from .physics import FlightModel, propagate

FloatArray = npt.NDArray[np.float64]
REV = 2.0 * math.pi


@dataclass(frozen=True)
class Throw:
    """Release state, world frame, SI: position (3,), velocity (3,), spin (3,) rad/s."""

    position: FloatArray
    velocity: FloatArray
    spin: FloatArray
    style: int = -1

    @property
    def state(self) -> FloatArray:
        return np.concatenate([self.position, self.velocity, self.spin])

    def to_json(self) -> dict[str, list[float]]:
        return {
            "position": [float(x) for x in self.position],
            "velocity": [float(x) for x in self.velocity],
            "spin": [float(x) for x in self.spin],
        }

    @classmethod
    def from_state(cls, state: FloatArray, style: int = -1) -> Throw:
        s = np.asarray(state, dtype=np.float64)
        return cls(s[0:3].copy(), s[3:6].copy(), s[6:9].copy(), style)


@dataclass(frozen=True)
class ThrowerStyle:
    """Mean and spread of one human's throws."""

    release_height_m: tuple[float, float]
    distance_m: tuple[float, float]
    lateral_m: tuple[float, float]
    flight_time_s: tuple[float, float]
    spin_rev_s: tuple[float, float]
    spin_axis: tuple[float, float, float]
    """Preferred spin axis (unit); each throw's axis scatters around it."""
    axis_spread: float


def _make_styles() -> tuple[ThrowerStyle, ...]:
    rng = np.random.default_rng(20110509)  # fixed: the styles are part of the model
    styles = []
    for _ in range(14):
        axis = rng.normal(size=3)
        axis[1] -= 1.5  # humans mostly throw with some backspin about -y
        axis /= np.linalg.norm(axis)
        styles.append(
            ThrowerStyle(
                release_height_m=(float(rng.uniform(0.95, 1.75)), float(rng.uniform(0.03, 0.08))),
                distance_m=(float(rng.uniform(2.1, 3.4)), float(rng.uniform(0.05, 0.15))),
                lateral_m=(float(rng.uniform(-0.45, 0.45)), float(rng.uniform(0.03, 0.1))),
                flight_time_s=(float(rng.uniform(0.65, 1.15)), float(rng.uniform(0.02, 0.05))),
                spin_rev_s=(float(rng.uniform(0.0, 25.0)), float(rng.uniform(1.0, 5.0))),
                spin_axis=(float(axis[0]), float(axis[1]), float(axis[2])),
                axis_spread=float(rng.uniform(0.1, 0.5)),
            )
        )
    return tuple(styles)


THROWER_STYLES: tuple[ThrowerStyle, ...] = _make_styles()


def aim_velocity(
    position: FloatArray,
    spin: FloatArray,
    landing: FloatArray,
    flight_time: float,
    model: FlightModel,
    iterations: int = 8,
) -> FloatArray:
    """Release velocity that carries the ball from ``position`` to ``landing`` in
    ``flight_time`` under ``model`` (shooting; the miss shrinks by ~10× per iteration)."""
    p0 = np.asarray(position, dtype=np.float64)
    target = np.asarray(landing, dtype=np.float64)
    g = np.array([0.0, 0.0, model.gravity])
    v = (target - p0 + 0.5 * g * flight_time**2) / flight_time
    for _ in range(iterations):
        end = propagate(np.concatenate([p0, v, spin]), flight_time, model, h=0.005)
        miss = end[0:3] - target
        if float(np.max(np.abs(miss))) < 1e-7:
            break
        v = v - miss / flight_time
    return v


def _clipped_normal(rng: np.random.Generator, mean: float, std: float, limit: float) -> float:
    return float(mean + np.clip(rng.normal(0.0, std), -limit, limit))


def sample_throw(
    rng: np.random.Generator,
    model: FlightModel,
    target: FloatArray,
    impact_height: float,
    style: int | None = None,
    scatter_m: float = 0.15,
) -> Throw:
    """One human throw towards ``target`` (x, y) landing at ``impact_height``.

    The landing point scatters about the target by up to ``scatter_m`` in x and y (a
    human's aim); release point, flight time and spin follow the style.
    """
    k = int(rng.integers(len(THROWER_STYLES))) if style is None else int(style)
    st = THROWER_STYLES[k]
    tx, ty = float(target[0]), float(target[1])
    height = _clipped_normal(rng, *st.release_height_m, 0.15)
    height = min(max(height, 0.9), 1.8)
    distance = min(max(_clipped_normal(rng, *st.distance_m, 0.3), 2.0), 3.5)
    lateral = min(max(_clipped_normal(rng, *st.lateral_m, 0.2), -0.5), 0.5)
    flight = min(max(_clipped_normal(rng, *st.flight_time_s, 0.1), 0.6), 1.2)
    spin_mag = min(max(_clipped_normal(rng, *st.spin_rev_s, 8.0), 0.0), 30.0) * REV
    axis = np.asarray(st.spin_axis) + rng.normal(0.0, st.axis_spread, size=3)
    axis /= np.linalg.norm(axis)
    spin = spin_mag * axis
    along = math.sqrt(max(distance**2 - lateral**2, 0.0))
    position = np.array([tx + along, ty + lateral, height])
    landing = np.array(
        [
            tx + _clipped_normal(rng, 0.0, scatter_m / 2.0, scatter_m),
            ty + _clipped_normal(rng, 0.0, scatter_m / 2.0, scatter_m),
            impact_height,
        ]
    )
    velocity = aim_velocity(position, spin, landing, flight, model)
    return Throw(position, velocity, spin, k)
