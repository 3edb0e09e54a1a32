import math
import re

import numpy as np
import pytest

from core.frames import bc_to_normal
from core.safety import RacketSetpoint, SafetyEnvelope, Watchdog
from core.settings import Settings

S = Settings()


@pytest.fixture
def env() -> SafetyEnvelope:
    return SafetyEnvelope(S)


def test_setpoint_is_immutable_and_round_trips():
    sp = RacketSetpoint([0.5, 0.0, 0.45], 0.1, -0.2)
    with pytest.raises(ValueError):
        sp.position[0] = 1.0
    assert RacketSetpoint.from_array(sp.as_array()) == sp
    back = RacketSetpoint.from_pose(sp.pose())
    np.testing.assert_allclose(back.as_array(), sp.as_array(), atol=1e-12)
    np.testing.assert_allclose(sp.normal, bc_to_normal(0.1, -0.2))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        RacketSetpoint([0.5, 0.0])


def test_small_request_passes_unchanged(env):
    req = RacketSetpoint([0.51, 0.01, 0.46], 0.02, -0.01)
    out, why = env.apply(req, env.home, armed=True, estopped=False)
    assert out == req and why == ()


def test_disarmed_and_estopped_hold(env):
    req = RacketSetpoint([0.51, 0.0, 0.45])
    out, why = env.apply(req, env.home, armed=False, estopped=False)
    assert out == env.home and why == ("disarmed: holding position",)
    out, why = env.apply(req, env.home, armed=True, estopped=True)
    assert out == env.home and "e-stopped" in why[0]
    assert env.apply(None, env.home, True, False) == (env.home, ())


def test_non_finite_request_is_refused(env):
    out, why = env.apply(RacketSetpoint([math.nan, 0.0, 0.45]), env.home, True, False)
    assert out == env.home and "not finite" in why[0]


def test_random_requests_always_land_inside_every_limit(env, rng):
    prev = env.home
    lo, hi = env.lower, env.upper
    for _ in range(300):
        req = RacketSetpoint(
            rng.uniform([-0.5, -1.0, -0.5], [1.5, 1.0, 1.5]), *rng.uniform(-1.5, 1.5, 2)
        )
        out, why = env.apply(req, prev, True, False)
        assert np.all(out.position >= lo - 1e-12) and np.all(out.position <= hi + 1e-12)
        assert out.tilt_rad <= math.radians(S.work_zone.max_tilt_deg) + 1e-9
        assert np.linalg.norm(out.position - prev.position) <= S.safety.max_step_m + 1e-12
        assert abs(out.b - prev.b) <= math.radians(S.safety.max_step_deg) + 1e-12
        assert abs(out.c - prev.c) <= math.radians(S.safety.max_step_deg) + 1e-12
        assert env.solve(out) is not None
        if out != req:
            assert why, "every change carries a reason"
        prev = out


def test_refusals_name_the_limit(env):
    far = RacketSetpoint([0.9, 0.0, 0.45])
    _, why = env.apply(far, RacketSetpoint([0.74, 0.0, 0.45]), True, False)
    assert any(w.startswith("x 0.900 m outside the work zone [0.250, 0.750] m") for w in why)
    _, why = env.apply(
        RacketSetpoint([0.5, 0.0, 0.45], 0.0, 0.0),
        RacketSetpoint([0.5, 0, 0.45], 0.3, 0.0),
        True,
        False,
    )
    assert any(w.startswith("B step -17.2° beyond 5.0°") for w in why)


def test_unreachable_corner_moves_only_as_far_as_reachable(env):
    # near the base and low: outside what the arm reaches face-up (see test_kinematics)
    prev = RacketSetpoint([0.45, 0.0, 0.33])
    assert env.solve(prev) is not None
    target = RacketSetpoint([0.28, 0.0, 0.31])
    assert env.solve(target) is None
    for _ in range(20):  # step by step towards the corner, as a controller would
        prev, why = env.apply(target, prev, True, False)
        assert env.solve(prev) is not None
    assert any("out of reach" in w for w in "|".join(why).split("|"))
    assert np.linalg.norm(prev.position - target.position) > 0.01


def test_watchdog():
    wd = Watchdog(0.25, sources=("camera", "robot"))
    assert wd.expired(0.0) == "no camera data yet"
    wd.feed("camera", 0.0)
    wd.feed("robot", 0.1)
    assert wd.expired(0.2) is None
    assert wd.expired(0.3) == "camera silent for 0.300 s (limit 0.250 s)"
    wd.feed("camera", 0.29)
    wd.feed("camera", 0.1)  # an older time never moves it back
    assert wd.expired(0.36) == "robot silent for 0.260 s (limit 0.250 s)"
    wd.reset(1.0)
    assert wd.expired(1.2) is None
    with pytest.raises(ValueError, match="timeout_s"):
        Watchdog(0.0)


def test_derived_watchdog_limits_follow_the_period_and_the_gaps():
    from core.safety import GapTracker, derived_timeout

    assert derived_timeout(1 / 60, None) == 0.25  # the floor
    assert derived_timeout(0.1, None) == pytest.approx(0.6)  # six periods
    assert derived_timeout(1 / 60, 0.2) == pytest.approx(0.6)  # three p99 gaps
    assert derived_timeout(1 / 60, 5.0) == 1.0  # the ceiling: a dead sensor is still caught
    gaps = GapTracker(window=100)
    rng = np.random.default_rng(0)
    t = 0.0
    for _ in range(200):
        t += 1 / 60 + rng.exponential(0.002)
        gaps.add(t)
    assert 1 / 60 < gaps.quantile(0.99) < 1 / 60 + 0.02


def test_a_watchdog_keeps_a_limit_per_source():
    wd = Watchdog(0.25, ("camera", "robot"))
    wd.set_timeout("robot", 0.5)
    wd.reset(0.0)
    wd.feed("camera", 0.3)
    assert wd.expired(0.4) is None  # robot silent 0.4 s < its 0.5 s
    wd.feed("camera", 0.55)
    assert "robot silent" in wd.expired(0.6)


def test_every_setpoint_let_through_carries_its_checked_joints(env, rng):
    limit = math.radians(S.safety.max_joint_step_deg)
    prev = env.home
    assert prev.joints is not None and env.solve(prev, prev.joints) is not None
    for _ in range(200):
        req = RacketSetpoint(rng.uniform(env.lower, env.upper), *rng.uniform(-0.5, 0.5, 2))
        out, _ = env.apply(req, prev, True, False)
        assert out.joints is not None
        np.testing.assert_allclose(env.solve(out, prev.joints), out.joints, atol=1e-9)
        assert np.abs(out.joints - prev.joints).max() <= limit + 1e-12
        assert out == RacketSetpoint(out.position, out.b, out.c)  # equality is the pose's
        prev = out


def test_a_jump_to_another_arm_configuration_is_refused():
    # close to the A3 limit two 12 mm apart poses have their nearest solutions on different
    # arm configurations (A1 turns 180°): the envelope holds back and says which axis
    env = SafetyEnvelope(S)
    prev = RacketSetpoint([0.318, 0.078, 0.386], 0.225, -0.34)
    prev = prev.with_joints(env.solve(prev, env.home.joints))
    req = RacketSetpoint([0.317, 0.078, 0.374], 0.225, -0.34)
    q_jump = env.solve(req, prev.joints)
    assert np.degrees(np.abs(q_jump - prev.joints)).max() > 170.0
    out, why = env.apply(req, prev, True, False)
    assert np.degrees(np.abs(out.joints - prev.joints)).max() <= S.safety.max_joint_step_deg
    assert any(re.match(r"A\d step \d+\.\d° beyond 20\.0° per set-point: moved", w) for w in why)
