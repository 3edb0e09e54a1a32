"""The safety envelope between every controller and the robot link (SPEC Sec. 7 "Safety")."""

from __future__ import annotations

import math

import numpy as np

from ..frames import bc_to_normal
from ..kinematics import HOME_JOINTS, racket_joints
from ..settings import Settings
from ._setpoint import FloatArray, RacketSetpoint

_BISECTIONS = 8
# distance kept from every axis limit: the motion between set-points must not touch a limit
JOINT_MARGIN_DEG = 2.0


class SafetyEnvelope:
    """Clamps requested racket set-points to what is safe to send this cycle.

    Order: finite → work-zone box → tilt → step per cycle → reachable, limit-safe joints (with
    ``JOINT_MARGIN_DEG``) no joint farther than ``safety.max_joint_step_deg`` from the previous
    set-point's (the inverse kinematics may otherwise jump to another arm or wrist
    configuration between two close poses). Every set-point let through carries the joint
    solution checked (``RacketSetpoint.joints``), which the link's joint mode sends.
    Disarmed or e-stopped holds the previous set-point, which the link turns into a zero
    correction. Pure logic: one instance per link, called once per cycle.
    """

    def __init__(self, settings: Settings) -> None:
        z, s = settings.work_zone, settings.safety
        home = np.array(z.home_m)
        self.lower = np.array([home[0] - z.half_extent_x_m, home[1] - z.half_extent_y_m, z.z_min_m])
        self.upper = np.array([home[0] + z.half_extent_x_m, home[1] + z.half_extent_y_m, z.z_max_m])
        self._lower, self._upper = self.lower.tolist(), self.upper.tolist()
        self.max_tilt = math.radians(z.max_tilt_deg)
        self.max_step_m = s.max_step_m
        self.max_step_rad = math.radians(s.max_step_deg)
        self.max_joint_step_rad = math.radians(s.max_joint_step_deg)
        self.margin_rad = math.radians(JOINT_MARGIN_DEG)
        self.tool_offset_m = settings.robot.tool_offset_m
        self.joints: FloatArray = HOME_JOINTS.copy()
        """(6,) rad: the joint solution of the last set-point let through."""
        q_home = self.solve(RacketSetpoint(home))
        if q_home is None:
            raise ValueError(f"work_zone.home_m {z.home_m} is out of the arm's reach face up")
        self.joints = q_home
        self.home = RacketSetpoint(home, joints=q_home)

    def solve(self, setpoint: RacketSetpoint, q_ref: FloatArray | None = None) -> FloatArray | None:
        """Limit-safe joints (6,) for ``setpoint`` nearest ``q_ref`` (default: the last
        ones let through), or None."""
        x, y, z = setpoint.position.tolist()
        pose = np.array([x, y, z, 0.0, setpoint.b, setpoint.c])
        ref = self.joints if q_ref is None else q_ref
        return racket_joints(pose, self.tool_offset_m, ref, self.margin_rad)

    def apply(
        self,
        requested: RacketSetpoint | None,
        previous: RacketSetpoint,
        armed: bool,
        estopped: bool,
    ) -> tuple[RacketSetpoint, tuple[str, ...]]:
        """The set-point to send and the reasons for every change made to ``requested``."""
        if requested is None:
            return previous, ()
        if estopped or not armed:
            if requested == previous:
                return previous, ()
            return previous, (
                "e-stopped: holding position" if estopped else "disarmed: holding position",
            )
        if not requested.is_finite():
            return previous, (f"set-point not finite ({requested.as_array()}): holding position",)
        refusals: list[str] = []
        p = self._clamp_box(requested.position, refusals)
        b, c = self._clamp_tilt(requested.b, requested.c, refusals)
        p, b, c = self._limit_step(p, b, c, previous, refusals)
        b, c = self._clamp_tilt(b, c, [])
        candidate = RacketSetpoint(p, b, c)
        return self._reachable(candidate, previous, refusals), tuple(refusals)

    def _clamp_box(self, p: FloatArray, refusals: list[str]) -> FloatArray:
        values = p.tolist()
        if all(lo <= v <= hi for v, lo, hi in zip(values, self._lower, self._upper, strict=True)):
            return p
        out = np.clip(p, self.lower, self.upper)
        for axis, name in enumerate("xyz"):
            if out[axis] != p[axis]:
                refusals.append(
                    f"{name} {p[axis]:.3f} m outside the work zone "
                    f"[{self.lower[axis]:.3f}, {self.upper[axis]:.3f}] m: clamped to {out[axis]:.3f} m"
                )
        return out

    def _clamp_tilt(self, b: float, c: float, refusals: list[str]) -> tuple[float, float]:
        tilt = math.acos(max(-1.0, min(1.0, math.cos(b) * math.cos(c))))  # n_z = cos B cos C
        if tilt <= self.max_tilt:
            return b, c
        n = bc_to_normal(b, c)
        horizontal = n[:2] / np.linalg.norm(n[:2])
        n_new = np.array([*(math.sin(self.max_tilt) * horizontal), math.cos(self.max_tilt)])
        refusals.append(
            f"tilt {math.degrees(tilt):.1f}° beyond {math.degrees(self.max_tilt):.1f}°: clamped"
        )
        clamped = RacketSetpoint.from_normal(np.zeros(3), n_new)
        return clamped.b, clamped.c

    def _limit_step(
        self, p: FloatArray, b: float, c: float, previous: RacketSetpoint, refusals: list[str]
    ) -> tuple[FloatArray, float, float]:
        dp = p - previous.position
        dist = math.hypot(*dp.tolist())
        if dist > self.max_step_m:
            refusals.append(f"step {dist:.3f} m beyond {self.max_step_m:.3f} m per cycle: limited")
            p = previous.position + dp * (self.max_step_m / dist)
        angles = []
        for name, new, old in (("B", b, previous.b), ("C", c, previous.c)):
            d = new - old
            if abs(d) > self.max_step_rad:
                refusals.append(
                    f"{name} step {math.degrees(d):.1f}° beyond "
                    f"{math.degrees(self.max_step_rad):.1f}° per cycle: limited"
                )
                d = math.copysign(self.max_step_rad, d)
            angles.append(old + d)
        return p, angles[0], angles[1]

    def _reachable(
        self, candidate: RacketSetpoint, previous: RacketSetpoint, refusals: list[str]
    ) -> RacketSetpoint:
        q_prev = previous.joints if previous.joints is not None else self.solve(previous)
        q = self._step_ok(self.solve(candidate, q_prev), q_prev)
        if q is not None:
            self.joints = q
            return candidate.with_joints(q)
        if q_prev is None:
            refusals.append("set-point and previous pose out of reach or joint limits: holding")
            return previous
        # farthest point on the way from the previous set-point that is reachable with no
        # joint moving more than its step
        lo, hi, best = 0.0, 1.0, previous.with_joints(q_prev)
        a, z = previous.as_array(), candidate.as_array()
        for _ in range(_BISECTIONS):
            mid = 0.5 * (lo + hi)
            trial = RacketSetpoint.from_array(a + mid * (z - a))
            q = self._step_ok(self.solve(trial, q_prev), q_prev)
            if q is None:
                hi = mid
            else:
                lo, best = mid, trial.with_joints(q)
        reach = self.solve(candidate, q_prev)
        if reach is None:
            why = (
                f"pose ({', '.join(f'{v:.3f}' for v in candidate.position)}) m out of reach or "
                f"joint limits (margin {math.degrees(self.margin_rad):.1f}°)"
            )
        else:
            dq = np.abs(reach - q_prev)
            axis = int(np.argmax(dq))
            why = (
                f"A{axis + 1} step {math.degrees(dq[axis]):.1f}° beyond "
                f"{math.degrees(self.max_joint_step_rad):.1f}° per set-point"
            )
        refusals.append(f"{why}: moved {lo:.0%} of the way")
        assert best.joints is not None
        self.joints = best.joints
        return best

    def _step_ok(self, q: FloatArray | None, q_prev: FloatArray | None) -> FloatArray | None:
        """``q`` when it exists and no joint moves more than the step from ``q_prev``."""
        if q is None or q_prev is None:
            return q
        limit = self.max_joint_step_rad
        if max(abs(a - b) for a, b in zip(q.tolist(), q_prev.tolist(), strict=True)) > limit:
            return None
        return q
