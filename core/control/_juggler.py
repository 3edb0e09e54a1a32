"""The juggling state machine (SPEC Sec. 7, the paper's Sec. III-B) for an armed robot.

waiting → tracking (a ball in the air) → first hit → juggling (hit after hit) → lost →
waiting. One predictor follows the ball; after every hit it restarts from the narrow
bounce prior. Every camera frame goes through :meth:`Juggler.on_frame`; the racket
set-point at any time comes from :meth:`Juggler.setpoint`, and :meth:`Juggler.next_change`
says when it changes next (so a loop can command the stroke on time, between frames).
Arming, disarming and e-stop are the application's; this machine only runs while armed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

import numpy as np
import numpy.typing as npt

from ..events import EventKind, LossReason
from ..prediction import ImpactPrediction, NoPrediction, bounce_prior, make_predictor
from ..settings import Settings
from ._pid import ImpactPid, tilted_direction
from ._stroke import Stroke, peak_stroke_speed, plan_stroke

FloatArray = npt.NDArray[np.float64]

PREPARE_S = 0.20  # "time runs out": plan with what we have this long before the up command
HIT_WINDOW_S = 0.06  # a rising ball this close before the planned impact counts as hit
MISS_AFTER_S = 0.12  # no rise this long after the planned impact: missed
UNSEEN_S = 0.5  # no measurement for this long while tracking: lost
LOST_HOLD_S = 1.0  # lost → waiting after this long
BELOW_PLANE_M = 0.12  # a ball measured this far below the impact plane is past the racket
START_ABOVE_M = 0.10  # a new ball must be seen this far above the impact plane


class Phase(StrEnum):
    WAITING = "waiting"
    TRACKING = "tracking"
    JUGGLING = "juggling"
    LOST = "lost"


# The event a phase change is, by the phase entered (JUGGLING only from TRACKING: the catch)
_ENTERED = {
    Phase.TRACKING: EventKind.START,
    Phase.JUGGLING: EventKind.CAUGHT,
    Phase.LOST: EventKind.LOST,
}


@dataclass(frozen=True)
class JugglerEvent:
    """Something the application records or shows: what happened (``kind``), for people
    (``detail``, free text: never parse it), the phase entered if the phase changed, and
    why the ball was lost (``loss``, LOST events only)."""

    t: float
    kind: EventKind
    detail: str
    phase: Phase | None = None
    loss: LossReason | None = None


class Juggler:
    """The armed controller: predictor + stroke planning + PID + hit/loss detection."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings
        self.predictor = make_predictor(settings.predictor.kind, settings)
        c = settings.controller
        self.pid = ImpactPid(c.pid_kp, c.pid_ki, c.pid_kd, math.radians(c.pid_limit_deg))
        self.phase = Phase.WAITING
        self.bounces = 0
        self.stroke: Stroke | None = None
        self.prediction: ImpactPrediction | NoPrediction | None = None
        self.events: list[JugglerEvent] = []
        self._last_seen = -math.inf
        self._last_z: float | None = None
        self._phase_since = 0.0
        self._committed = False  # the stroke's up command has been given
        self._xy_rest = np.array(settings.work_zone.home_m[:2], dtype=np.float64)

    # -- configuration ------------------------------------------------------------------
    def configure(self, settings: Settings) -> None:
        """New parameters from the next frame on; a new predictor kind from the next ball."""
        self.settings = settings
        c = settings.controller
        self.pid.kp, self.pid.ki, self.pid.kd = c.pid_kp, c.pid_ki, c.pid_kd
        self.pid.limit_rad = math.radians(c.pid_limit_deg)

    def reset(self, t: float = 0.0) -> None:
        """Back to waiting for a throw, the racket home, no bounces."""
        self._set_phase(t, Phase.WAITING, "reset")
        self.bounces = 0
        self.stroke = None
        self.prediction = None
        self.pid.reset()
        self._xy_rest = np.array(self.settings.work_zone.home_m[:2], dtype=np.float64)

    # -- per frame ----------------------------------------------------------------------
    def on_frame(
        self, t: float, p_world: FloatArray | None, cov: FloatArray | None = None
    ) -> ImpactPrediction | NoPrediction | None:
        """One camera frame at trigger time ``t``: the measured ball (3,) or None if not seen.

        Returns the predictor's answer when it ran."""
        if p_world is None:
            self._check_timeouts(t)
            return None
        z_i = self.settings.controller.impact_height_m
        if self.phase is Phase.LOST:
            self._check_timeouts(t)
            self._last_seen, self._last_z = t, float(p_world[2])
            return None
        if self.phase is Phase.WAITING:
            if p_world[2] < z_i + START_ABOVE_M:
                return None
            self.predictor = make_predictor(self.settings.predictor.kind, self.settings)
            self.bounces = 0
            self.pid.reset()
            self.stroke = None
            self._committed = False
            self._last_z = None
            self._set_phase(t, Phase.TRACKING, "ball seen")
        if self._hit_seen(t, p_world):
            self._on_hit(t, p_world)
        elif (
            self.stroke is not None
            and self._committed
            and (t > self.stroke.t_impact + MISS_AFTER_S or p_world[2] < z_i - BELOW_PLANE_M)
        ):
            self._lose(t, LossReason.PASSED)
            return None
        self._last_seen, self._last_z = t, float(p_world[2])
        result = self.predictor.update(t, np.asarray(p_world, dtype=np.float64), cov)
        self.prediction = result
        if isinstance(result, ImpactPrediction):
            self._maybe_plan(t, result)
        return result

    def setpoint(self, t: float) -> FloatArray:
        """Requested racket ``(x, y, z, B, C)`` at ``t`` (before the safety envelope)."""
        if self.stroke is not None and self.phase in (Phase.TRACKING, Phase.JUGGLING):
            if not self._committed and t >= self.stroke.t_up:
                self._commit(t)
            if t < self.stroke.t_down:
                return self.stroke.setpoint(t)
            return np.array([*self.stroke.xy, self.stroke.z_low, 0.0, 0.0])
        home = self.settings.work_zone.home_m
        rest = self._rest_height()
        xy = self._xy_rest if self.phase is Phase.JUGGLING else np.asarray(home[:2])
        return np.array([xy[0], xy[1], rest, 0.0, 0.0])

    def next_change(self, t: float) -> float | None:
        """The next time after ``t`` at which :meth:`setpoint` changes by itself, if any."""
        if self.stroke is None:
            return None
        for tc in (self.stroke.t_up, self.stroke.t_down):
            if tc > t:
                return tc
        return None

    def take_events(self) -> list[JugglerEvent]:
        events, self.events = self.events, []
        return events

    # -- internals ----------------------------------------------------------------------
    def _rest_height(self) -> float:
        """Where the racket waits: the stroke's low point for a level hit at the plane."""
        s = self.settings
        _, tau_peak = peak_stroke_speed(s)
        face = s.controller.impact_height_m - s.ball.radius_m
        return face - 0.5 * s.robot.max_accel_m_s2 * tau_peak**2

    def _set_phase(
        self, t: float, phase: Phase, reason: str, loss: LossReason | None = None
    ) -> None:
        if phase is not self.phase:
            kind = _ENTERED.get(phase, EventKind.PHASE)
            self.events.append(JugglerEvent(t, kind, f"{phase.value}: {reason}", phase, loss))
        self.phase = phase
        self._phase_since = t

    def _lose(self, t: float, loss: LossReason) -> None:
        self.stroke = None
        self._committed = False
        self._set_phase(t, Phase.LOST, loss.value, loss)

    def _check_timeouts(self, t: float) -> None:
        if self.phase is Phase.LOST and t - self._phase_since >= LOST_HOLD_S:
            self._set_phase(t, Phase.WAITING, "ready for a throw")
        elif self.phase in (Phase.TRACKING, Phase.JUGGLING):
            if t - self._last_seen > UNSEEN_S:
                self._lose(t, LossReason.NOT_SEEN)
            elif (
                self.stroke is not None
                and self._committed
                and (t > self.stroke.t_impact + MISS_AFTER_S + UNSEEN_S)
            ):
                self._lose(t, LossReason.NO_REBOUND)

    def _hit_seen(self, t: float, p_world: FloatArray) -> bool:
        """A rise between two frames near or after the planned impact of a given stroke."""
        s = self.stroke
        return (
            s is not None
            and self._committed
            and self._last_z is not None
            and t >= s.t_impact - HIT_WINDOW_S
            and float(p_world[2]) > self._last_z
        )

    def _on_hit(self, t: float, p_world: FloatArray) -> None:
        s = self.stroke
        assert s is not None
        self.bounces += 1
        first = self.phase is Phase.TRACKING
        self._set_phase(t, Phase.JUGGLING, "first catch" if first else "hit")
        self.events.append(JugglerEvent(t, EventKind.BOUNCE, f"bounce {self.bounces}"))
        g = self.settings.air.gravity_m_s2
        v_now = s.v_out - np.array([0.0, 0.0, g * max(0.0, t - s.t_impact)])
        self.predictor.reset(bounce_prior(p_world, v_now, s.spin_out, self.settings))
        self._xy_rest = s.xy.copy()
        self.stroke = None
        self._committed = False

    def _maybe_plan(self, t: float, pred: ImpactPrediction) -> None:
        """Sample and hold: plan once converged (or when time runs out); revise until the up
        command goes out."""
        if self._committed:
            return
        c = self.settings.controller
        cov = pred.cov
        var_p = max(float(cov[0, 0]), float(cov[1, 1]), float(cov[2, 2]))
        # the stds against the limits, squared (a negative variance is a zero std)
        converged = (
            var_p <= c.converge_pos_std_m**2 and float(cov[6, 6]) <= c.converge_time_std_s**2
        )
        late = t >= pred.time - c.t0_s - PREPARE_S
        if not (converged or late) or pred.time <= t:
            return
        error = np.asarray(c.target_m, dtype=np.float64) - pred.position[:2]
        direction = tilted_direction(self.pid.output(error))
        first_plan = self.stroke is None
        mean = self.predictor.mean
        spin = None if mean is None else mean[6:9]
        self.stroke = plan_stroke(pred, direction, self.settings, spin)
        if first_plan:
            why = "converged" if converged else "time running out"
            self.events.append(JugglerEvent(t, EventKind.STROKE, f"planned ({why}), n={pred.n}"))

    def _commit(self, t: float) -> None:
        s = self.stroke
        assert s is not None
        c = self.settings.controller
        self.pid.commit(np.asarray(c.target_m, dtype=np.float64) - s.impact[:2])
        self._committed = True
