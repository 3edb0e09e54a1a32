"""The predictor contract shared by the linear KF and the UKF (SPEC Sec. 3)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Prior:
    """Initial state mean (9,) ``(p, v, ω)`` and covariance (9, 9), world frame, SI.

    The linear KF uses the first six components only.
    """

    mean: FloatArray
    cov: FloatArray

    def to_json(self) -> dict[str, list]:
        """``{"mean": [9], "cov": [[9] * 9]}`` — the learned-prior file format."""
        return {
            "mean": [float(x) for x in self.mean],
            "cov": [[float(x) for x in row] for row in self.cov],
        }

    @classmethod
    def from_json(cls, data: object) -> Prior:
        """Inverse of ``to_json``; raises ``ValueError`` naming what is wrong."""
        if not isinstance(data, dict) or "mean" not in data or "cov" not in data:
            raise ValueError('prior: expected an object with "mean" (9) and "cov" (9×9)')
        try:
            mean = np.asarray(data["mean"], dtype=np.float64)
            cov = np.asarray(data["cov"], dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError("prior: mean and cov must be numbers") from None
        if mean.shape != (9,):
            raise ValueError(f"prior: mean must have 9 entries, got shape {mean.shape}")
        if cov.shape != (9, 9):
            raise ValueError(f"prior: cov must be 9×9, got shape {cov.shape}")
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(cov))):
            raise ValueError("prior: mean and cov must be finite")
        if not np.allclose(cov, cov.T, rtol=1e-9, atol=1e-12):
            raise ValueError("prior: cov must be symmetric")
        if np.min(np.linalg.eigvalsh(cov)) <= 0.0:
            raise ValueError("prior: cov must be positive definite")
        return cls(mean, cov)


@dataclass(frozen=True)
class ImpactPrediction:
    """Predicted crossing of ``z = z_i`` going down, after ``n`` measurements.

    ``cov`` is the (7, 7) covariance of ``(x_i (3), v_i (3), t_i)``.
    """

    n: int
    t_measurement: float
    position: FloatArray
    velocity: FloatArray
    time: float
    cov: FloatArray

    @property
    def position_std(self) -> FloatArray:
        return np.sqrt(np.clip(np.diag(self.cov)[0:3], 0.0, None))

    @property
    def velocity_std(self) -> FloatArray:
        return np.sqrt(np.clip(np.diag(self.cov)[3:6], 0.0, None))

    @property
    def time_std(self) -> float:
        return float(np.sqrt(max(self.cov[6, 6], 0.0)))


@dataclass(frozen=True)
class NoPrediction:
    """No usable prediction after ``n`` measurements, and why
    (e.g. "too few measurements", "no crossing ahead", "measurement rejected")."""

    n: int
    reason: str


class Predictor(Protocol):
    """Feed measurements one at a time; after each, an impact prediction or why not."""

    impact_height: float

    def reset(self, prior: Prior | None = None) -> None:
        """Start a new flight (the learned prior unless one is given)."""

    def update(
        self, t: float, p_world: FloatArray, cov: FloatArray | None = None
    ) -> ImpactPrediction | NoPrediction:
        """Incorporate one measurement (3,) at absolute time ``t`` (optionally with its
        (3, 3) covariance) and predict the impact."""

    @property
    def state(self) -> tuple[FloatArray, FloatArray] | None:
        """Current state mean (9,) and covariance (9, 9), or None before any measurement."""

    @property
    def mean(self) -> FloatArray | None:
        """The mean of ``state`` alone (a copy), without copying the covariance: the
        real-time loop reads it every frame."""
