"""The hitting stroke: maximum impulse (SPEC Sec. 7) and the apex-height hold.

The robot takes only position set-points, reached after a dead time and with limited
acceleration. A stroke is two commands: up by ``δz`` at ``t_up``, back down at ``t_up + ΔT``.
Maximum impulse (the paper) times ``t_up = t_i − T_0`` so the racket is at its top speed when
the ball arrives. The apex hold (beyond the paper) times the hit earlier on the accelerating
part of the stroke instead, so the racket's speed at impact gives the wanted rebound.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numba
import numpy as np
import numpy.typing as npt

from ..frames import bc_to_normal
from ..physics import FlightModel
from ..settings import Settings
from ._contact import SHELL_INERTIA, contact_impulse
from ._reflection import _reflection_bc

if TYPE_CHECKING:  # the predictors (filterpy, scipy) load with the juggler, not the contact model
    from ..prediction import ImpactPrediction

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class Stroke:
    """One planned hit. Times absolute (s); positions world (m); angles rad (A = 0)."""

    t_impact: float
    t_up: float
    t_down: float
    xy: FloatArray  # (2,) racket face centre during the stroke
    z_low: float
    z_high: float
    b: float
    c: float
    racket_speed: float  # expected up-speed at impact, m/s
    v_in: FloatArray  # (3,) predicted ball velocity at impact
    v_out: FloatArray  # (3,) expected ball velocity after the hit
    spin_out: FloatArray  # (3,) expected ball spin after the hit, rad/s
    impact: FloatArray  # (3,) predicted ball centre at impact

    def setpoint(self, t: float) -> FloatArray:
        """Commanded ``(x, y, z, B, C)`` at ``t``: low before ``t_up``, high until ``t_down``."""
        z = self.z_high if self.t_up <= t < self.t_down else self.z_low
        return np.array([self.xy[0], self.xy[1], z, self.b, self.c])

    @property
    def normal(self) -> FloatArray:
        return bc_to_normal(self.b, self.c)


def launch_speed_for_height(height_m: float, model: FlightModel) -> float:
    """Vertical launch speed (m/s) that rises ``height_m`` under gravity and quadratic drag."""
    if height_m <= 0.0:
        return 0.0
    if model.k_drag <= 0.0:
        return math.sqrt(2.0 * model.gravity * height_m)
    v_terminal_sq = model.gravity / model.k_drag
    return math.sqrt(v_terminal_sq * math.expm1(2.0 * model.k_drag * height_m))


def peak_stroke_speed(settings: Settings) -> tuple[float, float]:
    """``(u_peak, τ_peak)``: top racket speed of a ``δz`` up-stroke under the robot's speed
    and acceleration limits, and the time from motion start to reaching it."""
    dz = settings.controller.delta_z_m
    a, v_max = settings.robot.max_accel_m_s2, settings.robot.max_speed_m_s
    u = min(v_max, math.sqrt(a * dz))
    return u, u / a


@dataclass(frozen=True)
class _StrokeLimits:
    """What a stroke's plan takes from the settings alone (computed once per settings)."""

    u_peak: float
    tau_peak: float
    v_want: float | None  # launch speed for the apex hold, None: maximum impulse


_limits_cache: tuple[Settings, _StrokeLimits] | None = None


def _limits(settings: Settings) -> _StrokeLimits:
    """The settings' stroke limits; the last settings' are kept (the loop plans with one
    settings object until it is tuned)."""
    global _limits_cache
    cached = _limits_cache
    if cached is not None and cached[0] is settings:
        return cached[1]
    u_peak, tau_peak = peak_stroke_speed(settings)
    apex = settings.controller.apex_height_m
    v_want = None
    if apex is not None:
        v_want = launch_speed_for_height(
            apex, FlightModel.from_settings(settings.ball, settings.air)
        )
    limits = _StrokeLimits(u_peak, tau_peak, v_want)
    _limits_cache = (settings, limits)
    return limits


@numba.njit(cache=True)
def _aim(v_in, d, e, u, w, mu, r, k, position):  # pragma: no cover - compiled
    """The racket angles for the stroke, the ball's state after the contact (9,) and the
    face centre at impact (3,): :func:`reflection_bc`, the contact and the face in one call.
    A ball that would separate already goes on as it came."""
    b, c = _reflection_bc(v_in, d, e, u, w, mu, r, k, 10)
    n = np.array([math.cos(c) * math.sin(b), -math.sin(c), math.cos(b) * math.cos(c)])
    after = np.zeros(9)
    after[3:6] = v_in
    after[6:9] = w
    contact_impulse(after, n, u, e, mu, r, k)
    return b, c, after, position - r * n


def plan_stroke(
    prediction: ImpactPrediction,
    direction: FloatArray,
    settings: Settings,
    spin: FloatArray | None = None,
) -> Stroke:
    """The stroke that hits the predicted ball (spinning at ``spin`` (3,) rad/s, if known)
    so it leaves along ``direction`` (3,)."""
    c, robot = settings.controller, settings.robot
    a = robot.max_accel_m_s2
    limits = _limits(settings)
    u_peak, tau_peak = limits.u_peak, limits.tau_peak
    v_in = np.array(prediction.velocity, dtype=np.float64)
    if limits.v_want is None:
        u, tau = u_peak, tau_peak
        lead = c.t0_s
    else:
        u = (limits.v_want - c.restitution * abs(float(v_in[2]))) / (1.0 + c.restitution)
        u = min(max(u, 0.0), u_peak)
        tau = u / a
        lead = c.t0_s - tau_peak + tau  # T_0 = dead time + τ_peak, measured
    w = np.zeros(3) if spin is None else np.asarray(spin, dtype=np.float64)
    impact = np.array(prediction.position, dtype=np.float64)
    b, cc, after, face = _aim(
        v_in, np.asarray(direction, dtype=np.float64), float(c.restitution),
        np.array([0.0, 0.0, u]), w, float(c.friction), float(settings.ball.radius_m),
        SHELL_INERTIA, impact,
    )  # fmt: skip
    rise = 0.5 * a * tau * tau if tau < tau_peak else 0.5 * a * tau_peak**2
    z_low = float(face[2] - rise)
    t_up = prediction.time - lead
    return Stroke(
        t_impact=prediction.time,
        t_up=t_up,
        t_down=t_up + c.delta_t_s,
        xy=face[:2],
        z_low=z_low,
        z_high=z_low + c.delta_z_m,
        b=b,
        c=cc,
        racket_speed=u,
        v_in=v_in,
        v_out=after[3:6],
        spin_out=after[6:9],
        impact=impact,
    )
