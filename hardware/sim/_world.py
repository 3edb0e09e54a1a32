"""The simulated world: one ball flying under drag + Magnus, the moving racket, the floor.

No threads or clocks: the owner advances it to a time (wall clock live, virtual in batch),
handing it the racket's path over the interval (a ``RacketTrack``: the simulated robot's
recorded motion, or any pose function sampled by :class:`SampledTrack`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from core import FlightModel, Settings, Throw, sample_throw

from ._contact import FLOOR_CONTACT, RACKET_CONTACT, advance_ball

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

    def _draw_restitution(self) -> float:
        sim = self.settings.sim
        e = sim.racket_restitution + sim.racket_restitution_scatter * self.rng.standard_normal()
        return float(np.clip(e, 0.0, 1.0))

    def random_throw(self) -> Throw:
        c = self.settings.controller
        return sample_throw(self.rng, self.nominal_model, np.array(c.target_m), c.impact_height_m)

    def throw(self, throw: Throw | None = None) -> Throw:
        """Release a ball now (a random human throw unless one is given)."""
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
        return throw

    def remove_ball(self) -> None:
        self.state = None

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
