import math

import numpy as np
import pytest

from core.frames import abc_to_matrix, make_transform
from core.kinematics import (
    HOME_JOINTS,
    JOINT_LOWER,
    JOINT_UPPER,
    forward,
    inverse,
    is_reachable,
    joint_frames,
    nearest_inverse,
    racket_pose,
    racket_to_flange,
    within_limits,
)
from core.settings import Settings

TOOL = Settings().robot.tool_offset_m


def _random_regular_joints(rng: np.random.Generator, n: int) -> np.ndarray:
    """Joints inside the limits, away from the wrist (q5 = 0) and elbow-stretched singularities."""
    out = []
    while len(out) < n:
        q = rng.uniform(JOINT_LOWER, JOINT_UPPER)
        if (
            abs(math.sin(q[4])) > 0.05
            and abs(math.cos(q[2] - math.pi / 2 + math.atan2(0.405, 0.09))) < 0.99
        ):
            out.append(q)
    return np.array(out)


def test_home_pose_from_the_dh_table():
    # all joints zero: upper arm horizontal, forearm collinear, flange along the forearm (+x)
    T = forward(np.zeros(6))
    np.testing.assert_allclose(
        T[:3, 3], [0.075 + 0.365 + 0.405 + 0.080, 0.0, 0.335 + 0.090], atol=1e-12
    )
    np.testing.assert_allclose(T[:3, 2], [1.0, 0.0, 0.0], atol=1e-12)


def test_joint_frames_shape_and_chain():
    q = HOME_JOINTS
    F = joint_frames(q)
    assert F.shape == (7, 4, 4)
    np.testing.assert_array_equal(F[0], np.eye(4))
    np.testing.assert_allclose(F[6], forward(q))
    np.testing.assert_allclose(F[1][:3, 3], [0.0, 0.0, 0.335], atol=1e-12)


def test_ik_of_fk_recovers_the_joints(rng):
    for q in _random_regular_joints(rng, 500):
        T = forward(q)
        sols = inverse(T, q4_hint=q[3])
        assert 1 <= len(sols) <= 8
        for s in sols:  # every solution reaches the pose
            np.testing.assert_allclose(forward(s), T, atol=1e-9)
        wrapped = np.angle(np.exp(1j * (sols - q)))
        assert np.min(np.max(np.abs(wrapped), axis=1)) < 1e-7
        # and the nearest one, with the > 360° ranges of A4/A6, is q itself
        np.testing.assert_allclose(nearest_inverse(T, q), q, atol=1e-7)


def test_out_of_reach_has_no_solution():
    T = make_transform(np.eye(3), [1.5, 0.0, 0.4])
    assert inverse(T).shape == (0, 6)
    assert nearest_inverse(T, HOME_JOINTS) is None
    assert not is_reachable(T, TOOL)


def test_within_limits_and_margin():
    assert within_limits(HOME_JOINTS)
    q = HOME_JOINTS.copy()
    q[2] = JOINT_UPPER[2] - math.radians(1.0)
    assert within_limits(q) and not within_limits(q, margin_rad=math.radians(2.0))
    q[0] = math.radians(171.0)
    assert not within_limits(q)


def test_racket_tool_round_trip(rng):
    for q in _random_regular_joints(rng, 50):
        T_racket = racket_pose(q, TOOL)
        np.testing.assert_allclose(racket_to_flange(T_racket, TOOL), forward(q), atol=1e-12)
        # the face centre is tool_offset along the flange axis
        T_flange = forward(q)
        np.testing.assert_allclose(
            T_racket[:3, 3], T_flange[:3, 3] + TOOL * T_flange[:3, 2], atol=1e-12
        )


def test_home_racket_pose_is_face_up_at_home():
    s = Settings()
    T = make_transform(np.eye(3), np.array(s.work_zone.home_m))
    q = nearest_inverse(racket_to_flange(T, TOOL), HOME_JOINTS, margin_rad=math.radians(2.0))
    assert q is not None
    np.testing.assert_allclose(racket_pose(q, TOOL), T, atol=1e-9)


def _zone_coverage(n: int, rng: np.random.Generator, tilt_deg: float) -> float:
    z = Settings().work_zone
    lo = np.array([z.home_m[0] - z.half_extent_x_m, z.home_m[1] - z.half_extent_y_m, z.z_min_m])
    hi = np.array([z.home_m[0] + z.half_extent_x_m, z.home_m[1] + z.half_extent_y_m, z.z_max_m])
    ok = 0
    for _ in range(n):
        p = rng.uniform(lo, hi)
        tilt, az = math.radians(tilt_deg) * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
        R = abc_to_matrix(0.0, tilt * math.cos(az), tilt * math.sin(az))
        ok += is_reachable(make_transform(R, p), TOOL, margin_rad=math.radians(2.0))
    return ok / n


@pytest.mark.parametrize("tilt_deg", [0.0, 35.0])
def test_work_zone_coverage(tilt_deg):
    # The SPEC's zone reaches down to 0.30 m and in to 0.25 m from the base: with the KR 5's
    # limits (A3 ≤ 156°, A5 ±120°) no fixed racket mount reaches every corner, so the figure
    # is measured and kept from regressing; the envelope clamps to the reachable part.
    coverage = _zone_coverage(300, np.random.default_rng(3), tilt_deg)
    assert coverage > 0.9, coverage  # measured 0.955 face up, 0.944 tilted (n = 2000)


def test_centre_of_the_zone_reachable_at_every_tilt():
    z = Settings().work_zone
    for x in (0.5, 0.6, 0.7):
        for tilt in (0.0, 15.0, 35.0):
            for az in np.linspace(0, 2 * math.pi, 12, endpoint=False):
                t = math.radians(tilt)
                R = abc_to_matrix(0.0, t * math.cos(az), t * math.sin(az))
                p = [x, z.home_m[1], z.home_m[2]]
                assert is_reachable(make_transform(R, p), TOOL), (x, tilt, az)
