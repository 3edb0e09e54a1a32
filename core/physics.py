"""Ball flight: the ballistic model and the drag + Magnus model (SPEC Sec. 2).

State layout everywhere: ``s = (px, py, pz, vx, vy, vz, wx, wy, wz)`` in SI, world frame.
The hot loops (RK4 over many states, impact finding) are numba-compiled and take the
model as three floats ``(k_drag, k_magnus, gravity)`` so they stay free of Python objects.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from .settings import AirSettings, BallSettings

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class FlightModel:
    """Constants of ``dv/dt = -g e_z - k_drag |v| v + k_magnus (w x v)``."""

    k_drag: float
    k_magnus: float
    gravity: float = 9.81

    @classmethod
    def from_coefficients(
        cls,
        drag_coefficient: float,
        magnus_coefficient: float,
        radius_m: float = 0.020,
        mass_kg: float = 2.7e-3,
        air_density: float = 1.204,
        gravity: float = 9.81,
    ) -> FlightModel:
        area = math.pi * radius_m**2
        k_drag = air_density * area * drag_coefficient / (2.0 * mass_kg)
        k_magnus = 2.0 * air_density * magnus_coefficient * math.pi * radius_m**3 / mass_kg
        return cls(k_drag, k_magnus, gravity)

    @classmethod
    def from_settings(cls, ball: BallSettings, air: AirSettings) -> FlightModel:
        return cls.from_coefficients(
            air.drag_coefficient,
            air.magnus_coefficient,
            ball.radius_m,
            ball.mass_kg,
            air.density_kg_m3,
            air.gravity_m_s2,
        )

    @classmethod
    def ballistic(cls, gravity: float = 9.81) -> FlightModel:
        return cls(0.0, 0.0, gravity)

    @property
    def params(self) -> tuple[float, float, float]:
        return (self.k_drag, self.k_magnus, self.gravity)


# --- ballistic closed form -------------------------------------------------------------


def ballistic_state(
    p0: FloatArray, v0: FloatArray, t: float | FloatArray, gravity: float = 9.81
) -> tuple[FloatArray, FloatArray]:
    """Position and velocity after ``t`` seconds of gravity-only flight.

    ``t`` scalar → (3,), (3,); ``t`` of shape (K,) → (K, 3), (K, 3).
    """
    t_arr = np.asarray(t, dtype=np.float64)
    tt = t_arr[..., None]
    g = np.array([0.0, 0.0, gravity])
    p = p0 + v0 * tt - 0.5 * g * tt**2
    v = v0 - g * tt
    return p, v


def ballistic_impact(
    p0: FloatArray, v0: FloatArray, z_i: float, gravity: float = 9.81
) -> tuple[float, FloatArray, FloatArray] | None:
    """Later crossing of ``z = z_i`` going down: ``(dt, p_i, v_i)`` or None if none ahead.

    ``dt`` is relative to the state's time (SPEC 2.1, the later root).
    """
    disc = v0[2] ** 2 + 2.0 * gravity * (p0[2] - z_i)
    if disc < 0.0:
        return None
    dt = (v0[2] + math.sqrt(disc)) / gravity
    if dt < 0.0:
        return None
    p, v = ballistic_state(p0, v0, dt, gravity)
    return float(dt), p, v


# --- drag + Magnus, numba kernels ------------------------------------------------------


@numba.njit(cache=True, fastmath=False, inline="always")
def _accel(vx, vy, vz, wx, wy, wz, kd, km, g):  # pragma: no cover - compiled
    speed = math.sqrt(vx * vx + vy * vy + vz * vz)
    ax = -kd * speed * vx + km * (wy * vz - wz * vy)
    ay = -kd * speed * vy + km * (wz * vx - wx * vz)
    az = -g - kd * speed * vz + km * (wx * vy - wy * vx)
    return ax, ay, az


@numba.njit(cache=True)
def _rk4_step(s, out, h, kd, km, g):  # pragma: no cover - compiled
    """One RK4 step of one state ``s`` (9,) into ``out`` (9,). ``out`` may alias ``s``."""
    px, py, pz, vx, vy, vz, wx, wy, wz = s[0], s[1], s[2], s[3], s[4], s[5], s[6], s[7], s[8]
    a1x, a1y, a1z = _accel(vx, vy, vz, wx, wy, wz, kd, km, g)
    h2 = 0.5 * h
    v2x, v2y, v2z = vx + h2 * a1x, vy + h2 * a1y, vz + h2 * a1z
    a2x, a2y, a2z = _accel(v2x, v2y, v2z, wx, wy, wz, kd, km, g)
    v3x, v3y, v3z = vx + h2 * a2x, vy + h2 * a2y, vz + h2 * a2z
    a3x, a3y, a3z = _accel(v3x, v3y, v3z, wx, wy, wz, kd, km, g)
    v4x, v4y, v4z = vx + h * a3x, vy + h * a3y, vz + h * a3z
    a4x, a4y, a4z = _accel(v4x, v4y, v4z, wx, wy, wz, kd, km, g)
    h6 = h / 6.0
    out[0] = px + h6 * (vx + 2.0 * v2x + 2.0 * v3x + v4x)
    out[1] = py + h6 * (vy + 2.0 * v2y + 2.0 * v3y + v4y)
    out[2] = pz + h6 * (vz + 2.0 * v2z + 2.0 * v3z + v4z)
    out[3] = vx + h6 * (a1x + 2.0 * a2x + 2.0 * a3x + a4x)
    out[4] = vy + h6 * (a1y + 2.0 * a2y + 2.0 * a3y + a4y)
    out[5] = vz + h6 * (a1z + 2.0 * a2z + 2.0 * a3z + a4z)
    out[6] = wx
    out[7] = wy
    out[8] = wz


@numba.njit(cache=True)
def _propagate_many(states, duration, h, kd, km, g):  # pragma: no cover - compiled
    n = states.shape[0]
    out = states.copy()
    if duration <= 0.0:
        return out
    steps = int(math.ceil(duration / h - 1e-12))
    hh = duration / steps
    for i in range(n):
        s = out[i]
        for _ in range(steps):
            _rk4_step(s, s, hh, kd, km, g)
    return out


@numba.njit(cache=True)
def _hermite_crossing(z0, vz0, z1, vz1, h, target):  # pragma: no cover - compiled
    """Fraction u in [0, 1] where the cubic Hermite of z on the step equals ``target``.

    Newton on the cubic from the linear guess, kept inside the bracket by bisection.
    """
    lo, hi = 0.0, 1.0  # f(lo) >= 0 >= f(hi) with f = z(u) - target (going down)
    denom = z0 - z1
    u = (z0 - target) / denom if denom != 0.0 else 0.5
    m0 = vz0 * h
    m1 = vz1 * h
    for _ in range(30):
        u2 = u * u
        u3 = u2 * u
        h00 = 2.0 * u3 - 3.0 * u2 + 1.0
        h10 = u3 - 2.0 * u2 + u
        h01 = -2.0 * u3 + 3.0 * u2
        h11 = u3 - u2
        f = h00 * z0 + h10 * m0 + h01 * z1 + h11 * m1 - target
        if f > 0.0:
            lo = u
        else:
            hi = u
        d00 = 6.0 * u2 - 6.0 * u
        d10 = 3.0 * u2 - 4.0 * u + 1.0
        d01 = -6.0 * u2 + 6.0 * u
        d11 = 3.0 * u2 - 2.0 * u
        df = d00 * z0 + d10 * m0 + d01 * z1 + d11 * m1
        step_ok = df < 0.0
        if step_ok:
            un = u - f / df
            if un <= lo or un >= hi:
                un = 0.5 * (lo + hi)
        else:
            un = 0.5 * (lo + hi)
        if abs(un - u) < 1e-14:
            u = un
            break
        u = un
    return u


@numba.njit(cache=True)
def _impact_many(states, z_i, h, t_max, kd, km, g, times, impact_states, found):  # pragma: no cover
    """For each state find the next downward crossing of ``z = z_i`` within ``t_max``.

    Steps with RK4 of size ``h``; on the bracketing step the crossing is located on the
    cubic Hermite of ``z`` (endpoint positions and velocities), then the state is reached
    by one RK4 step of that length from the step's start and polished by a Newton step
    in time, so the result carries RK4 accuracy rather than the interpolant's.
    """
    n = states.shape[0]
    prev = np.empty(9)
    cur = np.empty(9)
    tmp = np.empty(9)
    for i in range(n):
        found[i] = False
        times[i] = np.nan
        for k in range(9):
            cur[k] = states[i, k]
            impact_states[i, k] = np.nan
        t = 0.0
        if cur[2] == z_i and cur[5] < 0.0:
            found[i] = True
            times[i] = 0.0
            for k in range(9):
                impact_states[i, k] = cur[k]
            continue
        while t < t_max:
            if cur[2] < z_i and cur[5] <= 0.0:
                break  # below the plane and going down: it never comes back
            for k in range(9):
                prev[k] = cur[k]
            _rk4_step(prev, cur, h, kd, km, g)
            if prev[2] > z_i >= cur[2] or (prev[2] == z_i and cur[2] < z_i and prev[5] < 0.0):
                u = _hermite_crossing(prev[2], prev[5], cur[2], cur[5], h, z_i)
                dt = u * h
                _rk4_step(prev, tmp, dt, kd, km, g)
                for _ in range(2):
                    if tmp[5] == 0.0:
                        break
                    corr = (tmp[2] - z_i) / tmp[5]
                    dt = dt - corr
                    _rk4_step(prev, tmp, dt, kd, km, g)
                    if abs(corr) < 1e-13:
                        break
                found[i] = True
                times[i] = t + dt
                for k in range(9):
                    impact_states[i, k] = tmp[k]
                break
            t += h


def propagate(
    states: FloatArray, duration: float, model: FlightModel, h: float = 0.01
) -> FloatArray:
    """Advance states (9,) or (N, 9) by ``duration`` seconds with fixed-step RK4 (step ≤ h)."""
    arr = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float64)
    out = _propagate_many(arr, float(duration), float(h), *model.params)
    return out[0] if np.ndim(states) == 1 else out


@dataclass(frozen=True)
class ImpactBatch:
    """Crossings of ``z = z_i`` going down for N states."""

    found: npt.NDArray[np.bool_]  # (N,)
    dt: FloatArray  # (N,) seconds from the states' time; NaN where not found
    states: FloatArray  # (N, 9) state at the crossing; NaN where not found


def find_impacts(
    states: FloatArray,
    z_i: float,
    model: FlightModel,
    h: float = 0.02,
    t_max: float = 3.0,
) -> ImpactBatch:
    """Next downward crossing of the plane ``z = z_i`` for every row of ``states`` (N, 9).

    A ball below the plane going up is followed until it comes back down through it;
    one below the plane going down (or that never gets back up within ``t_max``) has none.
    """
    arr = np.ascontiguousarray(np.atleast_2d(states), dtype=np.float64)
    n = arr.shape[0]
    times = np.empty(n)
    out = np.empty((n, 9))
    found = np.empty(n, dtype=np.bool_)
    _impact_many(arr, float(z_i), float(h), float(t_max), *model.params, times, out, found)
    return ImpactBatch(found, times, out)


def derivative(state: FloatArray, model: FlightModel) -> FloatArray:
    """Time derivative of one state (9,) or many (N, 9) — for reference solvers and tests."""
    s = np.asarray(state, dtype=np.float64)
    v = s[..., 3:6]
    w = s[..., 6:9]
    speed = np.linalg.norm(v, axis=-1, keepdims=True)
    a = -model.k_drag * speed * v + model.k_magnus * np.cross(w, v)
    a[..., 2] -= model.gravity
    return np.concatenate([v, a, np.zeros_like(w)], axis=-1)


def mechanical_energy_per_mass(state: FloatArray, gravity: float = 9.81) -> FloatArray:
    """Mechanical energy per unit mass, ½|v|² + g z, for (9,) or (N, 9) states."""
    s = np.asarray(state, dtype=np.float64)
    return 0.5 * np.sum(s[..., 3:6] ** 2, axis=-1) + gravity * s[..., 2]


def reference_impact(
    state: FloatArray,
    z_i: float,
    model: FlightModel,
    rtol: float = 1e-12,
    atol: float = 1e-12,
    t_max: float = 3.0,
    method: str = "DOP853",
) -> tuple[float, FloatArray] | None:
    """Crossing by ``scipy.integrate.solve_ivp`` with an event: the reference for tests and
    benchmarks, never the production path. Returns ``(dt, state_at_crossing)`` or None."""
    from scipy.integrate import solve_ivp

    def rhs(_t: float, s: FloatArray) -> FloatArray:
        return derivative(s, model)

    def event(_t: float, s: FloatArray) -> float:
        return s[2] - z_i

    event.terminal = True  # type: ignore[attr-defined]
    event.direction = -1.0  # type: ignore[attr-defined]
    sol = solve_ivp(
        rhs,
        (0.0, t_max),
        np.asarray(state, dtype=np.float64),
        method=method,
        rtol=rtol,
        atol=atol,
        events=event,
    )
    if sol.t_events[0].size == 0:
        return None
    return float(sol.t_events[0][0]), np.asarray(sol.y_events[0][0])
