import math

import numpy as np
import pytest

from core.control import (
    EventKind,
    ImpactPid,
    Juggler,
    Phase,
    launch_speed_for_height,
    mirror_normal,
    outgoing_velocity,
    plan_stroke,
    reflection_bc,
    tilted_direction,
)
from core.frames import bc_to_normal, make_transform
from core.physics import FlightModel, propagate
from core.prediction import ImpactPrediction
from core.settings import Settings
from hardware.sim import SimWorld


def _racket_pose(b: float, c: float, centre: np.ndarray):
    n = bc_to_normal(b, c)
    x = np.cross([0.0, 1.0, 0.0], n)
    x /= np.linalg.norm(x)
    T = make_transform(np.column_stack([x, np.cross(n, x), n]), centre)
    return lambda t: T


def test_reflection_sends_the_ball_straight_up_from_any_direction():
    """World with e = 1, no friction, still racket tilted by (B, C): the ball leaves along +z."""
    s = Settings()
    s = s.model_copy(
        update={
            "sim": s.sim.model_copy(
                update={
                    "racket_restitution": 1.0,
                    "racket_restitution_scatter": 0.0,
                    "racket_friction": 0.0,
                }
            )
        }
    )
    rng = np.random.default_rng(0)
    world = SimWorld(s, rng)
    for _ in range(40):
        v_in = np.array([rng.uniform(-3, 3), rng.uniform(-2, 2), -rng.uniform(2, 6)])
        b, c = reflection_bc(v_in)
        n = bc_to_normal(b, c)
        assert np.allclose(n, mirror_normal(v_in), atol=1e-12)  # exact B, C (no small angles)
        centre = np.array([0.5, 0.0, 0.43])
        # release the ball 4 cm above the contact point, arriving at about v_in
        p_contact = centre + s.ball.radius_m * n
        world.throw()
        world.model = FlightModel.ballistic()
        world.state = np.concatenate(
            [
                p_contact - v_in * 0.01 - [0, 0, 0.5 * 9.81 * 1e-4],
                v_in + [0, 0, 9.81 * 0.01],
                np.zeros(3),
            ]
        )
        world.t = 0.0
        world.advance_to(0.05, _racket_pose(b, c, centre))
        (hit,) = world.take_hits()
        v_out = hit.velocity_out
        assert np.linalg.norm(v_out[:2]) < 1e-6 * np.linalg.norm(v_out)
        assert v_out[2] > 0


def test_reflection_with_restitution_and_moving_racket_hits_the_wanted_direction():
    rng = np.random.default_rng(1)
    for _ in range(50):
        v_in = np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), -rng.uniform(2, 6)])
        d = tilted_direction(rng.uniform(-0.2, 0.2, size=2))
        u = np.array([0.0, 0.0, rng.uniform(0.0, 1.5)])
        b, c = reflection_bc(v_in, d, 0.87, u)
        v = outgoing_velocity(v_in, bc_to_normal(b, c), 0.87, u)
        assert np.allclose(v / np.linalg.norm(v), d, atol=1e-9)


def test_pid_signs_clip_and_anti_windup():
    pid = ImpactPid(kp=0.5, ki=0.2, kd=0.1, limit_rad=0.1)
    e = np.array([0.04, -0.02])
    out = pid.output(e)
    assert out[0] > 0 > out[1]  # towards the target
    assert np.array_equal(out, pid.output(e))  # output has no side effect
    for _ in range(100):
        pid.commit(np.array([1.0, 0.0]))
    assert np.all(np.abs(pid.output(np.array([1.0, 0.0]))) <= 0.1)
    assert abs(pid.integral[0]) <= 0.1 / 0.2 + 1e-12  # integral clamped
    pid.reset()
    assert not np.any(pid.integral) and pid.previous is None
    d = tilted_direction(np.array([0.1, 0.0]))
    assert math.atan2(d[0], d[2]) == pytest.approx(0.1)


def test_launch_speed_reaches_the_height_under_drag():
    model = FlightModel.from_settings(Settings().ball, Settings().air)
    v0 = launch_speed_for_height(0.8, model)
    assert v0 > math.sqrt(2 * 9.81 * 0.8)  # drag costs height
    s = np.array([0, 0, 0, 0, 0, v0, 0, 0, 0], dtype=float)
    top = max(propagate(s, t, model, h=0.001)[2] for t in np.linspace(0.2, 0.6, 401))
    assert top == pytest.approx(0.8, abs=2e-3)


def _prediction(t_i=1.0, v=(0.3, -0.2, -4.0), p=(0.55, 0.05, 0.45)):
    return ImpactPrediction(20, 0.5, np.array(p), np.array(v), t_i, np.eye(7) * 1e-6)


def test_stroke_timing_and_geometry():
    s = Settings()
    c = s.controller.model_copy(update={"apex_height_m": None})  # maximum impulse
    s = s.model_copy(update={"controller": c})
    pred = _prediction()
    stroke = plan_stroke(pred, np.array([0, 0, 1.0]), s)
    assert stroke.t_up == pytest.approx(pred.time - c.t0_s)
    assert stroke.t_down == pytest.approx(stroke.t_up + c.delta_t_s)
    assert stroke.z_high - stroke.z_low == pytest.approx(c.delta_z_m)
    # the face point under the ball is the ball centre minus one radius along the normal
    face = pred.position - s.ball.radius_m * stroke.normal
    assert np.allclose(stroke.xy, face[:2])
    assert stroke.setpoint(stroke.t_up - 1e-3)[2] == stroke.z_low
    assert stroke.setpoint(stroke.t_up)[2] == stroke.z_high
    assert stroke.setpoint(stroke.t_down)[2] == stroke.z_low
    v = stroke.v_out
    assert np.linalg.norm(v[:2]) < 1e-9 * np.linalg.norm(v)  # vertical exit
    # apex hold: a fast ball gets a slower stroke, timed later
    apex = s.model_copy(update={"controller": c.model_copy(update={"apex_height_m": 0.5})})
    slow = plan_stroke(pred, np.array([0, 0, 1.0]), apex)
    assert 0.0 <= slow.racket_speed < stroke.racket_speed
    assert slow.t_up > stroke.t_up


def _ballistic_frames(t0, p0, v0, t_end, rate=60.0, g=9.81):
    ts = t0 + np.arange(0, t_end - t0, 1.0 / rate)
    dt = ts - t0
    return ts, p0 + v0 * dt[:, None] - 0.5 * g * dt[:, None] ** 2 * np.array([0, 0, 1.0])


def test_state_machine_tracks_plans_hits_and_loses():
    s = Settings()
    s = s.model_copy(update={"predictor": s.predictor.model_copy(update={"kind": "linear"})})
    j = Juggler(s)
    assert j.phase is Phase.WAITING
    j.on_frame(0.0, np.array([0.5, 0.0, 0.3]))  # a ball below the plane does not start a flight
    assert j.phase is Phase.WAITING
    home = j.setpoint(0.0)
    assert np.allclose(home[:2], s.work_zone.home_m[:2]) and home[3] == home[4] == 0.0
    # a throw from 3 m out landing near the target at about t = 0.9 s
    p0, v0 = np.array([3.2, 0.1, 1.3]), np.array([-3.0, -0.1, 3.2])
    ts, ps = _ballistic_frames(0.0, p0, v0, 0.85)
    for t, p in zip(ts, ps, strict=True):
        j.on_frame(float(t), p)
        j.setpoint(float(t))
    assert j.phase is Phase.TRACKING
    assert j.stroke is not None
    t_i = j.stroke.t_impact
    assert j.next_change(0.0) == pytest.approx(j.stroke.t_up)
    assert j.setpoint(j.stroke.t_up)[2] == j.stroke.z_high  # up command given
    # the ball comes back up after the impact: a hit, and the predictor restarts
    ts2, ps2 = _ballistic_frames(t_i, j.stroke.impact, np.array([0, 0, 4.0]), t_i + 0.3)
    for t, p in zip(ts2[1:], ps2[1:], strict=True):
        j.on_frame(float(t), p)
    assert j.phase is Phase.JUGGLING and j.bounces == 1
    events = j.take_events()
    kinds = [e.kind for e in events]
    assert kinds[0] is EventKind.START and kinds.count(EventKind.BOUNCE) == 1
    assert EventKind.STROKE in kinds
    # the catch is a phase change (to juggling) followed by its bounce
    k = kinds.index(EventKind.CAUGHT)
    assert kinds[k + 1] is EventKind.BOUNCE and events[k].phase is Phase.JUGGLING
    assert all(
        (e.phase is None) == (e.kind in (EventKind.BOUNCE, EventKind.STROKE)) for e in events
    )
    # nothing seen for a while: lost, then waiting again
    t = float(ts2[-1])
    for k in range(1, 120):
        j.on_frame(t + k / 60.0, None)
    assert j.phase is Phase.WAITING
    changes = [(e.kind, e.phase) for e in j.take_events() if e.phase is not None]
    assert changes == [(EventKind.LOST, Phase.LOST), (EventKind.PHASE, Phase.WAITING)]


def test_state_machine_declares_a_miss():
    j = Juggler(Settings())
    p0, v0 = np.array([3.2, 0.1, 1.3]), np.array([-3.0, -0.1, 3.2])
    ts, ps = _ballistic_frames(0.0, p0, v0, 1.3)
    for t, p in zip(ts, ps, strict=True):
        j.setpoint(float(t))
        j.on_frame(float(t), p)
    assert j.phase is Phase.LOST
    (lost,) = [e for e in j.take_events() if e.kind is EventKind.LOST]
    assert "missed" in lost.detail and lost.phase is Phase.LOST
