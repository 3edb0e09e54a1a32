"""Measured throws for evaluation: 60 Hz noisy positions of a simulated flight, with truth."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..physics import FlightModel, find_impacts
from ..throws import Throw
from ._kernels import states_at

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class ImpactTruth:
    """The crossing of ``z = z_i`` going down: position (3,), velocity (3,), absolute time."""

    position: FloatArray
    velocity: FloatArray
    time: float


@dataclass(frozen=True)
class MeasuredThrow:
    """Measurements of one flight up to its first crossing of ``z_i``.

    ``t`` (K,) seconds (release at 0 for simulated throws), ``p`` (K, 3) positions in metres,
    world frame; ``truth`` the crossing, ``state0`` (9,) the true state at ``t[0]`` when known.
    """

    t: FloatArray
    p: FloatArray
    truth: ImpactTruth
    state0: FloatArray | None = None
    style: int = -1
    name: str = ""


def measure_throw(
    throw: Throw,
    model: FlightModel,
    impact_height: float,
    rng: np.random.Generator,
    rate_hz: float = 60.0,
    noise_std_m: float = 0.0015,
    h: float = 0.001,
) -> MeasuredThrow | None:
    """Sample ``throw`` flying under ``model`` at ``rate_hz`` from release to its crossing of
    ``impact_height``, with Gaussian noise ``noise_std_m`` per axis.

    The camera clock is not synchronised to the release: the first frame falls uniformly
    within the first frame interval. Returns None when the flight never crosses the plane.
    """
    state = throw.state
    impact = find_impacts(state[None, :], impact_height, model, h=h, t_max=5.0)
    if not impact.found[0]:
        return None
    t_impact = float(impact.dt[0])
    period = 1.0 / rate_hz
    first = float(rng.uniform(0.0, period))
    times = np.arange(first, t_impact, period)
    if times.size == 0:
        return None
    states = states_at(state, times, model, h=h)
    noisy = states[:, 0:3] + rng.normal(0.0, noise_std_m, size=(times.size, 3))
    truth = ImpactTruth(impact.states[0, 0:3].copy(), impact.states[0, 3:6].copy(), t_impact)
    return MeasuredThrow(times, noisy, truth, states[0].copy(), throw.style)
