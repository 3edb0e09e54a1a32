"""Recorded ball flights: the measured path as a smoothing spline, its crossing of a plane,
and its placement in the work zone.

A flight is the samples ``t, p`` of one recording up to its first bounce. The path through
them is a quadratic per axis (gravity's shape) plus a cubic smoothing spline of what the
quadratic leaves (scipy's ``make_smoothing_spline``) with a fixed equivalent bandwidth of
``SMOOTHING_S``: what the quadratic leaves is drag and Magnus, which change over the whole
flight, not over a few samples. Near the ends a natural spline's curvature goes to zero;
with the quadratic underneath that leaves gravity in place rather than removing it.
(Generalised cross-validation chose smoothings 10⁷ apart on flights of one launcher, and
took half a second a flight.)

Placing a flight moves it rigidly — a rotation about the vertical, a translation, a time
shift — none of which changes gravity or air drag, so the placed path is still a flight
that physics allows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy.interpolate import make_smoothing_spline
from scipy.optimize import brentq

from ..errors import LocatedError

FloatArray = npt.NDArray[np.float64]

BOUNCE_DROP_M = 0.1  # a bounce is a local minimum at least this far below the apex
MIN_SAMPLES = 8  # fewer samples before the bounce do not define a path
MAX_GAP_S = 0.05  # a longer hole in the samples leaves the spline guessing ...
MAX_GAP_STEPS = 5  # ... unless the recording is that sparse anyway (this many median steps)
ROOM_BELOW_M = 0.06  # measured path kept below the plane, where the racket may meet the ball
_SCAN_S = 0.001  # the crossing search samples the spline this finely before refining
SMOOTHING_S = 0.03  # the smoothing spline's equivalent kernel width


class RecordedFlightError(LocatedError, ValueError):
    """A recorded flight that cannot be used or placed: ``name: problem``."""

    def __init__(self, name: str, problem: str) -> None:
        super().__init__(name, problem)
        self.name = name


def first_bounce(z: FloatArray) -> int:
    """Index of the first local minimum of ``z`` (K,) well below the highest point before it
    (a table bounce; noise near the apex makes shallow minima), or the last index if the
    flight ends before it."""
    top = z[0]
    for i in range(1, z.size - 1):
        top = max(top, z[i])
        if z[i] < top - BOUNCE_DROP_M and z[i] <= z[i - 1] and z[i + 1] > z[i]:
            return i
    return z.size - 1


@dataclass(frozen=True)
class Crossing:
    """A downward crossing of a horizontal plane: time (s), position (3,), velocity (3,)."""

    t: float
    position: FloatArray
    velocity: FloatArray


def _rz(angle: float) -> FloatArray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class RecordedFlight:
    """One measured flight (samples before its first bounce) as a smooth path.

    World frame = ``Rz(rotation) · p_data + offset``, world time = data time + ``time_shift``
    (all zero until :meth:`placed`). Times and positions in s and m.
    """

    def __init__(self, t: FloatArray, p: FloatArray, name: str = "") -> None:
        t = np.asarray(t, dtype=np.float64)
        p = np.asarray(p, dtype=np.float64)
        if t.ndim != 1 or p.shape != (t.size, 3):
            raise RecordedFlightError(name, "need times (K,) and positions (K, 3)")
        if t.size < MIN_SAMPLES:
            raise RecordedFlightError(
                name, f"{t.size} samples before the bounce, need at least {MIN_SAMPLES}"
            )
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p))):
            raise RecordedFlightError(name, "samples are not all finite")
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            raise RecordedFlightError(name, "times do not increase")
        worst = int(np.argmax(steps))
        limit = max(MAX_GAP_S, MAX_GAP_STEPS * float(np.median(steps)))
        if steps[worst] > limit:
            raise RecordedFlightError(
                name,
                f"a gap of {steps[worst] * 1e3:.0f} ms in the samples at "
                f"t = {t[worst]:.3f} s (at most {limit * 1e3:.0f} ms)",
            )
        self.name = name
        self.t_data = t
        self.p_data = p
        self._t0 = float(t[0])
        tau = t - self._t0
        self._trend = np.stack([np.polyfit(tau, p[:, k], 2) for k in range(3)])  # (3, 3)
        resid = p - self._trend_at(tau)
        # the penalty weight whose equivalent kernel is SMOOTHING_S wide at this sample rate
        rate = (t.size - 1) / (t[-1] - t[0])
        self._spline = make_smoothing_spline(t, resid, lam=rate * SMOOTHING_S**4)
        self._dspline = self._spline.derivative()
        self.rotation = 0.0
        self.offset = np.zeros(3)
        self.time_shift = 0.0
        self._r = np.eye(3)
        self._first = self._t0  # data time the ball appears (placement may start it later)
        self.spin = np.zeros(3)
        """Spin (3,) rad/s, data frame: not measured; :meth:`with_spin` sets an estimate."""
        self.plane_z_data = math.nan
        """The data frame's plane height that placement put at the impact plane."""
        self._crossing = math.nan  # data time of that crossing

    # -- the path ---------------------------------------------------------------------
    def _trend_at(self, tau: FloatArray) -> FloatArray:
        return np.stack([np.polyval(self._trend[k], tau) for k in range(3)], axis=-1)

    def _trend_rate(self, tau: FloatArray) -> FloatArray:
        return np.stack([np.polyval(np.polyder(self._trend[k]), tau) for k in range(3)], axis=-1)

    @property
    def t_start(self) -> float:
        """World time of the first sample."""
        return float(self.t_data[0]) + self.time_shift

    @property
    def t_first(self) -> float:
        """World time the ball appears: the first sample, or the first above the floor once
        placed."""
        return self._first + self.time_shift

    @property
    def t_crossing(self) -> float:
        """World time of the placed path's crossing of the impact plane (NaN unplaced)."""
        return self._crossing + self.time_shift

    @property
    def t_end(self) -> float:
        """World time of the last sample: the measured path ends there."""
        return float(self.t_data[-1]) + self.time_shift

    def states(self, t: FloatArray) -> FloatArray:
        """World positions and velocities (K, 6) on the path at world times ``t`` (K,)
        (within ``[t_start, t_end]``; beyond it the spline extrapolates — do not rely on it)."""
        td = np.asarray(t, dtype=np.float64) - self.time_shift
        tau = td - self._t0
        p = self._trend_at(tau) + self._spline(td)
        v = self._trend_rate(tau) + self._dspline(td)
        out = np.empty((td.size, 6))
        out[:, 0:3] = p @ self._r.T + self.offset
        out[:, 3:6] = v @ self._r.T
        return out

    def state(self, t: float) -> FloatArray:
        """World position and velocity (6,) at world time ``t``."""
        return self.states(np.array([t]))[0]

    @property
    def spin_world(self) -> FloatArray:
        """The spin (3,) rad/s in the world frame (a rotation turns it with the path)."""
        return self._r @ self.spin

    def with_spin(self, spin: FloatArray) -> RecordedFlight:
        """A copy carrying the spin estimate ``spin`` (3,) rad/s, data frame (e.g. from a
        drag + Magnus fit of the samples; its component along the flight is unobservable)."""
        out = self.transformed(self.rotation, self.offset, self.time_shift)
        out.spin = np.asarray(spin, dtype=np.float64).copy()
        return out

    @property
    def samples(self) -> tuple[FloatArray, FloatArray]:
        """The recorded samples in the world frame: times (K,), positions (K, 3)."""
        return self.t_data + self.time_shift, self.p_data @ self._r.T + self.offset

    @property
    def noise_std_m(self) -> float:
        """RMS per axis of the samples about the path: the recording's noise, roughly."""
        t, p = self.samples
        return float(np.sqrt(np.mean((p - self.states(t)[:, 0:3]) ** 2)))

    def crossing(self, z: float) -> Crossing | None:
        """The path's first downward crossing of ``z = z`` (world) after its highest point,
        within the measured span; None if it has none."""
        t = np.arange(self.t_first, self.t_end, _SCAN_S)
        if t.size < 2:
            return None
        zz = self.states(t)[:, 2]
        top = int(np.argmax(zz))
        below = np.nonzero(zz[top:] <= z)[0]
        if below.size == 0 or below[0] == 0:
            return None
        k = top + int(below[0])
        tc = brentq(lambda tt: self.state(tt)[2] - z, t[k - 1], t[k], xtol=1e-10)
        s = self.state(tc)
        if s[5] >= 0.0:
            return None
        pos = s[0:3].copy()
        pos[2] = z
        return Crossing(float(tc), pos, s[3:6].copy())

    # -- placement --------------------------------------------------------------------
    def transformed(self, rotation: float, offset: FloatArray, time_shift: float) -> RecordedFlight:
        """A copy moved rigidly: rotated by ``rotation`` (rad) about the vertical, then
        translated by ``offset`` (3,), its clock shifted by ``time_shift`` (s), all applied
        to the data frame (the spline is shared, not refitted)."""
        out = object.__new__(RecordedFlight)
        out.__dict__.update(self.__dict__)
        out.rotation = float(rotation)
        out.offset = np.asarray(offset, dtype=np.float64).copy()
        out.time_shift = float(time_shift)
        out._r = _rz(out.rotation)
        return out

    def placed(
        self,
        target: FloatArray,
        release_t: float,
        plane_z: float | None = None,
        room_below_m: float = ROOM_BELOW_M,
        floor_z: float = 0.0,
    ) -> RecordedFlight:
        """The placement that puts the path's downward crossing of the data plane
        ``z = plane_z`` at ``target`` (3,) (world; its z is the impact plane), its horizontal
        velocity there along −x (the throw comes from +x), and the path's start at world time
        ``release_t``.

        ``plane_z`` (data frame) defaults to the lowest plane that leaves ``room_below_m`` of
        measured path below it, where a racket that is a little low still meets the ball.
        The path's start is its first sample above ``floor_z`` once placed (a time shift:
        a path that begins below the floor is released when it comes up through it).
        Raises ``RecordedFlightError`` saying why a flight cannot be placed.
        """
        name = self.name
        zz = self.p_data[:, 2]
        top = int(np.argmax(zz))
        low = float(np.min(zz[top:]))
        if plane_z is None:
            plane_z = low + room_below_m
            if plane_z >= float(zz[top]) - 0.02:
                raise RecordedFlightError(
                    name,
                    f"falls only {zz[top] - low:.3f} m after its highest point, "
                    f"need {room_below_m + 0.02:.2f} m to cross a plane with "
                    f"{room_below_m:.2f} m of path below it",
                )
        elif not math.isfinite(plane_z):
            raise RecordedFlightError(name, "the plane height must be finite")
        elif plane_z - low < room_below_m:
            raise RecordedFlightError(
                name,
                f"the path ends {plane_z - low:.3f} m below z = {plane_z:.3f} m, "
                f"need {room_below_m:.2f} m of path below the plane",
            )
        cross = self.transformed(0.0, np.zeros(3), 0.0).crossing(plane_z)
        if cross is None:
            raise RecordedFlightError(name, f"no downward crossing of z = {plane_z:.3f} m")
        vx, vy = float(cross.velocity[0]), float(cross.velocity[1])
        # aim the horizontal velocity along -x; a nearly vertical drop keeps its heading
        rotation = math.pi - math.atan2(vy, vx) if math.hypot(vx, vy) > 1e-3 else 0.0
        rotation = math.remainder(rotation, 2.0 * math.pi)
        offset = np.asarray(target, dtype=np.float64) - _rz(rotation) @ cross.position
        moved = self.transformed(rotation, offset, 0.0)
        _, p_world = moved.samples
        above = np.nonzero(p_world[:, 2] > floor_z)[0]
        if above.size == 0 or self.t_data[above[0]] >= cross.t:
            raise RecordedFlightError(name, "once placed, the path is below the floor")
        start = float(self.t_data[above[0]])
        out = moved.transformed(rotation, offset, release_t - start)
        out._first = start
        out.plane_z_data = float(plane_z)
        out._crossing = cross.t
        return out
