"""PID on the impact position (SPEC Sec. 7): tilt the outgoing direction so the ball walks
back to the wanted impact point, bounce by bounce."""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


class ImpactPid:
    """Discrete PID, one step per bounce, on the (2,) impact error ``target − predicted`` (m).

    The output is the tilt (2,) in rad of the wanted outgoing direction from vertical,
    about ``x`` and ``y`` motion: positive ``θ_x`` sends the ball towards ``+x``. ``output``
    is side-effect free (the plan may be revised while the prediction refines); ``commit``
    advances the integral and derivative once the stroke is issued.
    """

    def __init__(self, kp: float, ki: float, kd: float, limit_rad: float) -> None:
        self.kp, self.ki, self.kd = kp, ki, kd
        self.limit_rad = limit_rad
        self.integral = np.zeros(2)
        self.previous: FloatArray | None = None

    def reset(self) -> None:
        self.integral = np.zeros(2)
        self.previous = None

    def _terms(self, e: tuple[float, float]) -> tuple[list[float], list[float]]:
        """The integral and derivative after the error ``e``, per axis (plain floats: two
        numbers, where numpy's calls cost more than the arithmetic; replanned every frame)."""
        integral = [a + b for a, b in zip(self.integral.tolist(), e, strict=True)]
        if self.ki > 0.0:  # anti-windup: the integral alone never exceeds the tilt limit
            cap = self.limit_rad / self.ki
            integral = [min(max(v, -cap), cap) for v in integral]
        if self.previous is None:
            derivative = [0.0, 0.0]
        else:
            derivative = [a - b for a, b in zip(e, self.previous.tolist(), strict=True)]
        return integral, derivative

    def output(self, error: FloatArray) -> FloatArray:
        """Tilt (2,) rad for ``error`` (2,) m, clipped to ``±limit_rad``."""
        e = _pair(error)
        integral, derivative = self._terms(e)
        lim = self.limit_rad
        return np.array(
            [
                min(max(self.kp * ei + self.ki * ii + self.kd * di, -lim), lim)
                for ei, ii, di in zip(e, integral, derivative, strict=True)
            ]
        )

    def commit(self, error: FloatArray) -> None:
        e = _pair(error)
        integral, _ = self._terms(e)
        self.integral = np.array(integral)
        self.previous = np.array(e)


def _pair(error: FloatArray) -> tuple[float, float]:
    """The (2,) error as two floats."""
    x, y = np.asarray(error, dtype=np.float64).reshape(2).tolist()
    return x, y


def tilted_direction(tilt: FloatArray) -> FloatArray:
    """Unit direction (3,) tilted from ``+z`` by ``tilt`` (2,) rad towards ``+x`` and ``+y``."""
    tx, ty = math.tan(float(tilt[0])), math.tan(float(tilt[1]))
    norm = math.sqrt(tx * tx + ty * ty + 1.0)
    return np.array([tx / norm, ty / norm, 1.0 / norm])
