"""Camera model, undistortion, detection, triangulation and the stereo pipeline."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from core.physics import FlightModel, propagate
from core.settings import Settings
from core.throws import sample_throw
from core.vision import (
    DetectorConfig,
    PinholeCamera,
    StereoPipeline,
    StereoRig,
    Triangulator,
    closest_blob,
    detect_ball,
    find_blobs,
    triangulate_dlt,
)
from hardware.cameras import SimulatedCameraPair


@pytest.fixture(scope="module")
def settings() -> Settings:
    return Settings()


@pytest.fixture(scope="module")
def rig(settings: Settings) -> StereoRig:
    return StereoRig.from_settings(settings.camera_rig)


def _points_in_view(rng: np.random.Generator, n: int) -> np.ndarray:
    """World points in the throw volume (both default cameras see it)."""
    return np.column_stack(
        [rng.uniform(0.3, 3.8, n), rng.uniform(-0.5, 0.5, n), rng.uniform(0.4, 2.4, n)]
    )


def test_projection_matches_opencv(rig: StereoRig, rng: np.random.Generator) -> None:
    p = _points_in_view(rng, 200)
    for cam in rig.cameras:
        T = cam.T_cam_world
        rvec, _ = cv2.Rodrigues(T[:3, :3])
        ref, _ = cv2.projectPoints(p, rvec, T[:3, 3], cam.K, cam.dist)
        np.testing.assert_allclose(cam.project(p), ref.reshape(-1, 2), atol=1e-9)


def test_default_rig_sees_every_throw_and_the_work_zone(
    settings: Settings, rig: StereoRig, model: FlightModel
) -> None:
    rng = np.random.default_rng(3)
    pts = []
    for _ in range(30):
        s = sample_throw(rng, model, np.array([0.5, 0.0]), 0.45).state
        while s[2] > 0.45 or s[5] > 0.0:
            pts.append(s[:3].copy())
            s = propagate(s, 1 / 60, model, h=1 / 120)
    zone = [(x, y, z) for x in (0.25, 0.75) for y in (-0.25, 0.25) for z in (0.3, 0.7)]
    for cam in rig.cameras:
        assert cam.in_image(cam.project(np.array(pts)), 10.0).all(), cam.name
        assert cam.in_image(cam.project(np.array(zone)), 10.0).all(), cam.name
    assert rig.baseline_m == pytest.approx(1.0, abs=0.05)


def test_undistortion_inverts_the_lens_model_to_1e3_px(rig: StereoRig) -> None:
    g = np.stack(np.meshgrid(np.linspace(0, 639, 41), np.linspace(0, 479, 31)), -1).reshape(-1, 2)
    for cam in rig.cameras:
        xy = cam.undistort_normalised(g)
        back = cam.normalised_to_pixels(cam.distort(xy))
        assert np.abs(back - g).max() < 1e-3
        # OpenCV with many iterations agrees (its default of 5 would not, at the corners)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
        ref = cv2.undistortPoints(g.reshape(-1, 1, 2), cam.K, cam.dist, criteria=crit)
        np.testing.assert_allclose(xy, ref.reshape(-1, 2), atol=1e-6)


def test_triangulation_recovers_exact_points_and_matches_dlt(
    rig: StereoRig, rng: np.random.Generator
) -> None:
    p = _points_in_view(rng, 50)
    px = rig.project(p)
    tri = Triangulator(rig)
    for k in range(len(p)):
        m = tri.from_pixels(px[0, k], px[1, k])
        assert m is not None
        np.testing.assert_allclose(m.p_world, p[k], atol=1e-7)
        assert m.residual_px < 1e-6
        assert np.all(np.linalg.eigvalsh(m.cov_unit) > 0.0)
    np.testing.assert_allclose(triangulate_dlt(rig, px[0], px[1]), p, atol=1e-6)


def test_covariance_predicts_the_scatter(rig: StereoRig, rng: np.random.Generator) -> None:
    p = np.array([1.5, 0.1, 1.2])
    px = rig.project(p[None, :])[:, 0]
    tri = Triangulator(rig)
    sigma = 0.2
    samples = np.array(
        [
            tri.from_pixels(
                px[0] + rng.normal(0, sigma, 2), px[1] + rng.normal(0, sigma, 2)
            ).p_world
            for _ in range(3000)
        ]
    )
    predicted = tri.from_pixels(px[0], px[1]).cov_unit * sigma**2
    empirical = np.cov(samples.T)
    # depth (largest) direction within 10 %, the matrix within 15 % overall
    assert np.linalg.norm(empirical - predicted) / np.linalg.norm(predicted) < 0.15


def test_mismatched_pixels_have_a_large_residual(rig: StereoRig) -> None:
    p = np.array([1.0, 0.0, 1.0])
    px = rig.project(p[None, :])[:, 0]
    m = Triangulator(rig).from_pixels(px[0], px[1] + np.array([0.0, 8.0]))  # off the epipolar line
    assert m is not None and m.residual_px > 3.0


def _frame(settings: Settings, state: np.ndarray | None, seed: int = 0, distractors: bool = False):
    rig_s = settings.camera_rig.model_copy(update={"distractors": distractors})
    pair = SimulatedCameraPair(
        settings.model_copy(update={"camera_rig": rig_s}), np.random.default_rng(seed)
    )
    return pair, pair.render(0.0, state)


def test_detection_finds_the_rendered_ball_to_a_tenth_of_a_pixel(settings: Settings) -> None:
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    rng = np.random.default_rng(5)
    errors = []
    for k in range(20):
        p = _points_in_view(rng, 1)[0]
        pair, frame = _frame(settings, np.concatenate([p, np.zeros(6)]), seed=k)
        truth = pair.rig.project(p[None, :])[:, 0]
        for img, t in zip(frame.images, truth, strict=True):
            blob = detect_ball(img, cfg)
            assert blob is not None
            errors.append(np.linalg.norm(blob.centre_px - t))
    assert np.sqrt(np.mean(np.square(errors))) < 0.1


def test_smeared_ball_centre_is_the_mid_exposure_position(settings: Settings) -> None:
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    state = np.array([1.5, 0.0, 1.2, -9.0, 0.0, 4.0, 0.0, 0.0, 0.0])  # a fast ball
    pair, frame = _frame(settings, state)
    _, still = _frame(settings, np.concatenate([state[:3], np.zeros(6)]))
    truth = pair.rig.project(state[None, :3])[:, 0]
    for img, img_still, t in zip(frame.images, still.images, truth, strict=True):
        blob, blob_still = detect_ball(img, cfg), detect_ball(img_still, cfg)
        assert blob is not None and blob_still is not None
        # the light spreads over a longer streak (its dim ends stay under the threshold)
        lit, lit_still = np.count_nonzero(img > 40), np.count_nonzero(img_still > 40)
        assert lit > 1.1 * lit_still
        assert np.linalg.norm(blob.centre_px - t) < 0.15


def test_distractors_fail_the_shape_checks(settings: Settings) -> None:
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    for seed in range(5):
        _, frame = _frame(settings, None, seed=seed, distractors=True)
        for img in frame.images:
            _, binary = cv2.threshold(img, cfg.threshold_dn, 255, cv2.THRESH_BINARY)
            contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
            assert len(contours) >= 3  # the reflections are there and bright
            assert find_blobs(img, cfg) == []


def test_roi_search_and_fallback(settings: Settings) -> None:
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    p = np.array([1.2, 0.0, 1.0])
    pair, frame = _frame(settings, np.concatenate([p, np.zeros(6)]))
    truth = pair.rig.left.project(p[None, :])[0]
    near = detect_ball(frame.left, cfg, truth + np.array([10.0, -8.0]))
    far = detect_ball(frame.left, cfg, truth + np.array([200.0, 100.0]))  # ROI empty → full frame
    assert near is not None and far is not None
    np.testing.assert_allclose(near.centre_px, far.centre_px, atol=1e-9)


def test_window_pass_finds_the_blobs_opencv_finds(settings: Settings) -> None:
    """The compiled search-window pass against OpenCV's threshold + outer contours on
    windows of random discs, rings, frames, nested shapes, speckle and the image's edges:
    the same blobs, figure for figure (a shape inside another's hole is no outer contour)."""
    from core.vision._detect import _compiled_blobs, _contour_blobs

    rng = np.random.default_rng(21)
    cfg = DetectorConfig(min_area_px=1, max_area_px=1500, max_aspect=100, max_skewness=100)
    compared = nested = 0
    for _ in range(400):
        img = np.zeros((120, 120), np.uint8)
        for _ in range(rng.integers(1, 12)):
            c = tuple(int(v) for v in rng.integers(0, 120, 2))
            level, thick = int(rng.integers(90, 256)), int(rng.choice([-1, 1, 2, 3]))
            if rng.random() < 0.5:
                cv2.circle(img, c, int(rng.integers(1, 25)), level, thick)
            else:
                corner = (c[0] + int(rng.integers(-20, 20)), c[1] + int(rng.integers(-20, 20)))
                cv2.rectangle(img, c, corner, level, thick)
        if rng.random() < 0.3:
            img[rng.random(img.shape) < 0.05] = 200
        x0, y0 = (int(v) for v in rng.integers(-10, 80, 2))
        x1, y1 = x0 + int(rng.integers(3, 81)), y0 + int(rng.integers(3, 81))
        x0, y0, x1, y1 = max(0, x0), max(0, y0), min(120, x1), min(120, y1)
        if x1 - x0 < 3 or y1 - y0 < 3:
            continue
        img.flags.writeable = bool(rng.random() < 0.5)  # cameras hand over read-only frames

        def figures(blobs):
            return sorted((*b.centre_px, b.area_px, b.aspect, b.skewness, b.peak_dn) for b in blobs)

        ours = figures(_compiled_blobs(img, cfg, x0, y0, x1, y1))
        theirs = figures(_contour_blobs(img, cfg, x0, y0, x1, y1))
        assert ours == theirs, (x0, y0, x1, y1)
        compared += 1
        _, binary = cv2.threshold(img[y0:y1, x0:x1], cfg.threshold_dn, 255, cv2.THRESH_BINARY)
        _, hierarchy = cv2.findContours(binary, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
        nested += hierarchy is not None and bool(np.any(hierarchy[0, :, 3] >= 0))
    assert compared > 300 and nested > 25  # holes (and shapes in them) were among the cases


def test_closest_to_reference_wins_when_several_remain(settings: Settings) -> None:
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    pair, frame = _frame(settings, np.array([1.0, 0.0, 1.0, 0, 0, 0, 0, 0, 0]))
    img = frame.left.copy()
    other = pair.rig.left.project(np.array([[2.5, 0.0, 1.5]]))[0]
    cv2.circle(img, (int(other[0]), int(other[1])), 3, 230, -1)
    blobs = find_blobs(img, cfg)
    assert len(blobs) == 2
    chosen = closest_blob(blobs, other + 1.0)
    assert np.linalg.norm(chosen.centre_px - other) < 1.0


@pytest.mark.parametrize(
    "bad", [np.zeros((480, 640), np.uint8), np.full((480, 640), 255, np.uint8)]
)
def test_blank_or_saturated_images_give_no_measurement(
    settings: Settings, rig: StereoRig, bad
) -> None:
    pipe = StereoPipeline(rig, settings.camera_rig, settings.ball.radius_m)
    assert pipe.process(bad, bad, None) is None


def test_from_pixels_fast_path(settings: Settings, rig: StereoRig) -> None:
    pipe = StereoPipeline(rig, settings.camera_rig, settings.ball.radius_m)
    p = np.array([2.0, 0.2, 1.5])
    px = rig.project(p[None, :])[:, 0]
    m = pipe.from_pixels(px[0], px[1])
    np.testing.assert_allclose(m.p_world, p, atol=1e-7)
    # covariance scaled by the configured centroid noise
    std = settings.camera_rig.centroid_std_px
    tri = Triangulator(rig).from_pixels(px[0], px[1])
    np.testing.assert_allclose(m.cov, tri.cov_unit * std**2)


def _throw_errors(settings: Settings, n_throws: int, distractors: bool, seed: int):
    rig_s = settings.camera_rig.model_copy(update={"distractors": distractors})
    s = settings.model_copy(update={"camera_rig": rig_s})
    rng = np.random.default_rng(seed)
    pair = SimulatedCameraPair(s, rng)
    pipe = StereoPipeline(pair.rig, rig_s, s.ball.radius_m)
    model = FlightModel.from_settings(s.ball, s.air)
    errors, missing = [], 0
    for _ in range(n_throws):
        state = sample_throw(rng, model, np.array([0.5, 0.0]), 0.45).state
        pipe.reset()
        hint, t = None, 0.0
        while state[2] > 0.45 or state[5] > 0.0:
            frame = pair.render(t, state)
            m = pipe.process(frame.left, frame.right, hint)
            if m is None:
                missing += 1
            else:
                errors.append(np.linalg.norm(m.p_world - state[:3]))
                hint = m.p_world
            state = propagate(state, 1 / 60, model, h=1 / 120)
            t += 1 / 60
    return np.array(errors), missing


def test_rendered_throws_triangulate_within_3_mm(settings: Settings) -> None:
    errors, missing = _throw_errors(settings, 3, distractors=False, seed=11)
    assert missing == 0
    assert np.sqrt(np.mean(errors**2)) < 3e-3
    assert errors.max() < 6e-3


def test_distractors_never_produce_a_wrong_position(settings: Settings) -> None:
    errors, missing = _throw_errors(settings, 4, distractors=True, seed=12)
    assert len(errors) > 100
    # frames where the ball hides behind a reflection are dropped, never mismeasured
    assert errors.max() < 6e-3
    assert missing < 0.05 * (len(errors) + missing)


def test_camera_from_settings_matches_look_at(settings: Settings) -> None:
    cam_s = settings.camera_rig.cameras[0]
    cam = PinholeCamera.from_settings(cam_s, 640, 480)
    target = np.array(cam_s.look_at_m)
    np.testing.assert_allclose(cam.project(target[None, :])[0], cam.K[:2, 2], atol=1e-9)


def test_detection_never_fails_on_random_images(
    settings: Settings, rng: np.random.Generator
) -> None:
    cfg = DetectorConfig.from_settings(settings.camera_rig)
    for _ in range(10):
        img = rng.integers(0, 256, size=(480, 640), dtype=np.uint8)
        img[rng.random((480, 640)) < 0.99] = 0
        img = cv2.dilate(img, np.ones((3, 3), np.uint8))  # blobs of all shapes and sizes
        hint = rng.uniform(-100, 800, size=2)
        for blob in find_blobs(img, cfg) + [
            b for b in [detect_ball(img, cfg, hint)] if b is not None
        ]:
            assert 0 <= blob.centre_px[0] < 640 and 0 <= blob.centre_px[1] < 480
            assert cfg.min_area_px <= blob.area_px <= cfg.max_area_px


def test_cameras_are_immutable(rig: StereoRig) -> None:
    with pytest.raises(ValueError, match="read-only"):
        rig.left.K[0, 0] = 1.0
    with pytest.raises(ValueError, match="read-only"):
        rig.right.T_world_cam[0, 3] = 5.0
