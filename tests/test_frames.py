import math

import numpy as np
import pytest

from core.frames import (
    abc_to_matrix,
    bc_to_normal,
    look_at,
    matrix_to_abc,
    matrix_to_quat_wxyz,
    normal_to_bc,
    quat_wxyz_to_matrix,
    wxyz_to_xyzw,
    xyzw_to_wxyz,
)


def test_zero_angles_face_up():
    np.testing.assert_allclose(abc_to_matrix(0, 0, 0) @ [0, 0, 1], [0, 0, 1])


def test_normal_bc_round_trip(rng):
    for _ in range(500):
        n = rng.normal(size=3)
        n[2] = abs(n[2]) + 0.05  # facing up-ish (the racket never faces down)
        n /= np.linalg.norm(n)
        b, c = normal_to_bc(n)
        np.testing.assert_allclose(bc_to_normal(b, c), n, atol=1e-12)
        np.testing.assert_allclose(abc_to_matrix(0.0, b, c)[:, 2], n, atol=1e-12)


def test_small_angle_form_differs_from_exact():
    n = np.array([0.4, 0.4, 0.8])
    n /= np.linalg.norm(n)
    b, c = normal_to_bc(n)
    assert abs(c - math.atan(n[1] / n[2])) > 0.01  # the paper's formula would be wrong here


def test_abc_matrix_round_trip(rng):
    for _ in range(500):
        a, b, c = (
            rng.uniform(-math.pi, math.pi),
            rng.uniform(-1.5, 1.5),
            rng.uniform(-math.pi, math.pi),
        )
        R = abc_to_matrix(a, b, c)
        np.testing.assert_allclose(abc_to_matrix(*matrix_to_abc(R)), R, atol=1e-9)


def test_quaternion_round_trip_and_orders(rng):
    for _ in range(200):
        R = abc_to_matrix(*rng.uniform(-3, 3, 3))
        q = matrix_to_quat_wxyz(R)
        assert q[0] >= 0 and np.linalg.norm(q) == pytest.approx(1.0)
        np.testing.assert_allclose(quat_wxyz_to_matrix(q), R, atol=1e-12)
        np.testing.assert_allclose(xyzw_to_wxyz(wxyz_to_xyzw(q)), q)
    q = matrix_to_quat_wxyz(abc_to_matrix(math.pi / 2, 0, 0))
    np.testing.assert_allclose(wxyz_to_xyzw(q), [0, 0, math.sqrt(0.5), math.sqrt(0.5)], atol=1e-12)


def test_look_at_is_opencv_convention():
    T = look_at(np.array([0.0, -2.0, 1.0]), np.array([0.0, 0.0, 1.0]))
    R = T[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(R[:, 2], [0, 1, 0], atol=1e-12)  # forward
    np.testing.assert_allclose(R[:, 1], [0, 0, -1], atol=1e-12)  # image down = world down
