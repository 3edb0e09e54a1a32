"""The simulated world: one ball flying under drag + Magnus, the moving racket, the floor.

No threads or clocks: the owner advances it to a time (wall clock live, virtual in batch),
handing it the racket's path over the interval (a ``RacketTrack``: the simulated robot's
recorded motion, or any pose function sampled by :class:`SampledTrack`).

A ball can also follow a recorded flight (``core.prediction.RecordedFlight``, placed in the
work zone) instead of the model: it moves on the measured path up to its first contact with
the racket (found on that path, with the path's own velocity and the flight's spin
estimate), then flies on under the model from the contact's outcome. A path that ends
untouched hands over to the model there.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Protocol

import numpy as np
import numpy.typing as npt

from core.control import SHELL_INERTIA, contact_impulse
from core.physics import FlightModel
from core.settings import Settings
from core.throws import Throw, sample_throw

from ._contact import FLOOR_CONTACT, RACKET_CONTACT, advance_ball

if TYPE_CHECKING:  # the predictors' package (filterpy, scipy): not for the rig's own process
    from core.prediction import RecordedFlight

FloatArray = npt.NDArray[np.float64]
RacketPose = Callable[[float], FloatArray]
"""``racket_at(t) -> T_world_racket`` (4, 4): racket face centre and normal (its z axis)."""


class RacketTrack(Protocol):
    def track(self, t0: float, t1: float) -> FloatArray:
        """The racket face over ``[t0, t1]``: samples (M, 7) ``t, centre (3), normal (3)``
        in time order bracketing the interval, linear in between."""
        ...


class SampledTrack:
    """A ``RacketTrack`` from a pose function, sampled every ``step_s``."""

    def __init__(self, racket_at: RacketPose, step_s: float = 0.002) -> None:
        self.racket_at = racket_at
        self.step_s = step_s

    def track(self, t0: float, t1: float) -> FloatArray:
        k = max(1, math.ceil((t1 - t0) / self.step_s - 1e-9))
        out = np.empty((k + 1, 7))
        for i, tau in enumerate(np.linspace(t0, t1, k + 1)):
            T = self.racket_at(float(tau))
            out[i, 0], out[i, 1:4], out[i, 4:7] = tau, T[:3, 3], T[:3, 2]
        return out


_NO_TRACK = np.empty((0, 7))
REST_SPEED_M_S = 0.3  # a floor rebound slower than this leaves the ball lying: out of play
ARENA_HALF_WIDTH_M = 8.0


@dataclass(frozen=True)
class BallSnapshot:
    """The ball at time ``t``: state (9,) or None when no ball is in play."""

    t: float
    state: FloatArray | None
    throw_id: int
    floor_hits: int
    racket_hits: int = 0


@dataclass(frozen=True)
class RacketHit:
    """One ball–racket contact (world frame): the step's end time, the ball's position at the
    contact, its velocity just before and just after, its spin after, the restitution used."""

    t: float
    throw_id: int
    position: FloatArray
    velocity_in: FloatArray
    velocity_out: FloatArray
    spin_out: FloatArray
    restitution: float
    on_recorded_path: bool = False
    """The ball met the racket while on a recorded flight's measured path."""


class SimWorld:
    """Ball flight integrated at ≤ ``settings.sim.world_step_s``, racket contact, floor bounces.

    Each throw gets its own ``C_D``/``C_M`` scattered by ``sim.coefficient_scatter`` so the
    estimators' fixed model is not exactly the world's; each racket hit its own restitution
    ``racket_restitution ± racket_restitution_scatter``.
    """

    def __init__(self, settings: Settings, rng: np.random.Generator | None = None) -> None:
        self.settings = settings
        self.rng = rng if rng is not None else np.random.default_rng(settings.sim.seed)
        self.nominal_model = FlightModel.from_settings(settings.ball, settings.air)
        self.model = self.nominal_model
        self.t = 0.0
        self.state: FloatArray | None = None
        self.throw_id = 0
        self.floor_hits = 0
        self.racket_hits = 0
        self.hits: list[RacketHit] = []
        self._contact = np.zeros(4)
        self._event = np.zeros(9)
        self._next_restitution = self._draw_restitution()
        self.recorded: RecordedFlight | None = None
        """The recorded flight the ball is following, until its first contact or its end."""
        self.recorded_until: float | None = None
        """When the ball last left a recorded path (its contact or the path's end)."""

    def _draw_restitution(self) -> float:
        sim = self.settings.sim
        e = sim.racket_restitution + sim.racket_restitution_scatter * self.rng.standard_normal()
        return float(np.clip(e, 0.0, 1.0))

    def random_throw(self) -> Throw:
        c = self.settings.controller
        return sample_throw(self.rng, self.nominal_model, np.array(c.target_m), c.impact_height_m)

    def throw(self, throw: Throw | RecordedFlight | None = None) -> Throw:
        """Release a ball now: a random human throw unless one is given, or a recorded
        flight (its path re-timed to appear now). Returns the release state."""
        recorded = None
        if throw is not None and not isinstance(throw, Throw):  # a RecordedFlight
            recorded = throw.transformed(
                throw.rotation, throw.offset, throw.time_shift + self.t - throw.t_first
            )
            throw = Throw.from_state(np.concatenate([recorded.state(self.t), recorded.spin_world]))
        throw = throw if throw is not None else self.random_throw()
        air, ball, spread = (
            self.settings.air,
            self.settings.ball,
            self.settings.sim.coefficient_scatter,
        )
        self.model = FlightModel.from_coefficients(
            air.drag_coefficient * (1.0 + spread * float(self.rng.standard_normal())),
            air.magnus_coefficient * (1.0 + spread * float(self.rng.standard_normal())),
            ball.radius_m,
            ball.mass_kg,
            air.density_kg_m3,
            air.gravity_m_s2,
        )
        self.state = throw.state.copy()
        self.throw_id += 1
        self.floor_hits = 0
        self.racket_hits = 0
        self.recorded = recorded
        self.recorded_until = None
        return throw

    def remove_ball(self) -> None:
        self.state = None
        self.recorded = None

    def take_hits(self) -> list[RacketHit]:
        """Racket hits since the last call, oldest first."""
        hits, self.hits = self.hits, []
        return hits

    def advance_to(self, t: float, racket: RacketTrack | RacketPose | None = None) -> None:
        """Integrate the ball from ``self.t`` to ``t`` with the racket on ``racket``'s path
        (a ``RacketTrack``, or a pose function sampled every 2 ms; None: no racket)."""
        if self.state is None or t <= self.t:
            self.t = max(self.t, t)
            return
        if racket is None:
            path = _NO_TRACK
        elif hasattr(racket, "track"):
            path = racket.track(self.t, t)
        else:
            path = SampledTrack(racket).track(self.t, t)
        self._advance(t, np.ascontiguousarray(path, dtype=np.float64))

    def _advance(self, t: float, path: FloatArray) -> None:
        sim, r = self.settings.sim, self.settings.ball.radius_m
        radius = self.settings.robot.racket_radius_m
        c = self._contact
        c[1], c[2], c[3] = sim.racket_friction, sim.floor_restitution, sim.racket_friction
        if self.recorded is not None:
            self._follow_recorded(t, path)
        while self.state is not None and self.t < t - 1e-12:
            c[0] = self._next_restitution
            t_reached, code = advance_ball(
                self.state,
                self.t,
                t,
                sim.world_step_s,
                *self.model.params,
                r,
                path,
                radius,
                c,
                self._event,
            )
            self.t = float(t_reached)
            if code == RACKET_CONTACT:
                self.racket_hits += 1
                ev = self._event
                self.hits.append(
                    RacketHit(
                        self.t,
                        self.throw_id,
                        ev[0:3].copy(),
                        ev[3:6].copy(),
                        ev[6:9].copy(),
                        self.state[6:9].copy(),
                        c[0],
                    )
                )
                self._next_restitution = self._draw_restitution()
            elif code == FLOOR_CONTACT:
                self.floor_hits += 1
                if self.state[5] < REST_SPEED_M_S:
                    self.state = None
            if self.state is not None and np.max(np.abs(self.state[:2])) > ARENA_HALF_WIDTH_M:
                self.state = None
        self.t = max(self.t, t)

    def snapshot(self) -> BallSnapshot:
        state = None if self.state is None else self.state.copy()
        return BallSnapshot(self.t, state, self.throw_id, self.floor_hits, self.racket_hits)

    def _follow_recorded(self, t: float, path: FloatArray) -> None:
        """Move the ball along the recorded path towards ``t``, stopping at its first racket
        contact (the contact applied, the model takes over) or at the path's end or the
        floor (the model takes over from the path's state there)."""
        flight = self.recorded
        assert flight is not None and self.state is not None
        t1 = min(t, flight.t_end)
        if t1 > self.t:
            k = max(1, math.ceil((t1 - self.t) / self.settings.sim.world_step_s - 1e-9))
            ts = np.linspace(self.t, t1, k + 1)
            states = flight.states(ts)
            r = self.settings.ball.radius_m
            under = np.nonzero(states[:, 2] < r)[0]
            if under.size:  # the model finds the floor contact from the last state above it
                k = max(int(under[0]) - 1, 0)
                ts, states, t1 = ts[: k + 1], states[: k + 1], float(ts[k])
            if self._recorded_contact(flight, ts, states, path):
                return
            self.t = t1
            self.state = np.concatenate([states[-1], flight.spin_world])
            if not under.size and t1 < flight.t_end:
                return
        self.recorded = None
        self.recorded_until = self.t

    def _recorded_contact(
        self, flight: RecordedFlight, ts: FloatArray, states: FloatArray, path: FloatArray
    ) -> bool:
        """The first racket contact of the path sampled at ``ts`` (K,) with ``states`` (K, 6),
        the racket on ``path`` (M, 7) linear between samples (as the model's kernel reads
        it). Applies it and returns True, or False when the ball passes untouched."""
        radius = self.settings.robot.racket_radius_m
        if path.shape[0] == 0 or radius <= 0.0:
            return False
        r = self.settings.ball.radius_m
        centre, normal = racket_face_at(path, ts)
        gap = np.einsum("ij,ij->i", states[:, 0:3] - centre, normal) - r
        for i in np.nonzero((gap[:-1] >= 0.0) & (gap[1:] < 0.0))[0]:
            f = gap[i] / (gap[i] - gap[i + 1])
            tc = float(ts[i] + f * (ts[i + 1] - ts[i]))
            s = np.concatenate([flight.state(tc), flight.spin_world])
            (c,), (n,) = racket_face_at(path, np.array([tc]))
            d = s[0:3] - c
            lateral = d - (d @ n) * n
            if lateral @ lateral > radius * radius:
                continue  # past the rim
            event = np.concatenate([s[0:6], np.zeros(3)])
            e = self._next_restitution
            if not contact_impulse(
                s,
                n,
                _racket_velocity(path, tc),
                e,
                self.settings.sim.racket_friction,
                r,
                SHELL_INERTIA,
            ):
                continue  # separating already
            event[6:9] = s[3:6]
            self.t, self.state = tc, s
            self.racket_hits += 1
            self.hits.append(
                RacketHit(
                    tc, self.throw_id, event[0:3], event[3:6], event[6:9], s[6:9].copy(), e, True
                )
            )
            self._next_restitution = self._draw_restitution()
            self.recorded = None
            self.recorded_until = tc
            return True
        return False


def racket_face_at(path: FloatArray, ts: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Racket face centres (K, 3) and unit normals (K, 3) at ``ts`` on ``path`` (M, 7),
    linear between samples and held beyond the ends."""
    cols = np.stack([np.interp(ts, path[:, 0], path[:, j]) for j in range(1, 7)], axis=1)
    normal = cols[:, 3:6] / np.linalg.norm(cols[:, 3:6], axis=1, keepdims=True)
    return cols[:, 0:3], normal


def _racket_velocity(path: FloatArray, t: float) -> FloatArray:
    """The racket centre's velocity (3,) on the path segment holding ``t`` (zero if held)."""
    m = path.shape[0]
    seg = min(max(int(np.searchsorted(path[:, 0], t)) - 1, 0), m - 1)
    if seg >= m - 1:
        return np.zeros(3)
    span = path[seg + 1, 0] - path[seg, 0]
    return (path[seg + 1, 1:4] - path[seg, 1:4]) / span if span > 0.0 else np.zeros(3)
