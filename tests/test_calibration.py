"""Calibration end to end on rendered chessboards, the robot-frame fit, the calibration
file, and the ``juggler calibrate`` commands."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest

from app import calibration as cal
from app.cli import main
from core.frames import make_transform, rot_x, rot_z
from core.settings import Settings
from core.vision import CalibrationError, StereoRig, Triangulator, fit_rigid_transform

PATTERN = (9, 6)
SQUARE = 0.08


@pytest.fixture(scope="module")
def rendered(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Ten chessboard pairs and ball-on-racket samples from the simulated rig."""
    out = tmp_path_factory.mktemp("calib")
    cal.render_calibration_set(Settings(), out, views=10, seed=3, pattern=PATTERN, square_m=SQUARE)
    return out


def _images(folder: Path) -> list[Path]:
    return sorted(folder.glob("*.png"))


@pytest.fixture(scope="module")
def stereo_result(rendered: Path):
    truth = StereoRig.from_settings(Settings().camera_rig)
    start = cal.RigCalibration(truth)
    return truth, *cal.calibrate_stereo_images(
        start, _images(rendered / "left"), _images(rendered / "right"), PATTERN, SQUARE
    )


def test_stereo_calibration_recovers_the_rendered_rig(stereo_result) -> None:
    truth, calib, summary = stereo_result
    for est, cam in zip(calib.rig.cameras, truth.cameras, strict=True):
        for i, j in [(0, 0), (1, 1), (0, 2), (1, 2)]:  # fx, fy, cx, cy within 0.5 %
            assert est.K[i, j] == pytest.approx(cam.K[i, j], rel=5e-3), (cam.name, i, j)
        np.testing.assert_allclose(est.dist[:2], cam.dist[:2], atol=0.01)
    assert abs(calib.rig.baseline_m - truth.baseline_m) < 1e-3
    assert summary["stereo"]["rms_px"] < 0.3
    assert summary["rejected"] == []
    # the left camera keeps its pose; the right is placed by the stereo result
    np.testing.assert_allclose(calib.rig.left.T_world_cam, truth.left.T_world_cam)
    np.testing.assert_allclose(
        calib.rig.right.T_world_cam[:3, 3], truth.right.T_world_cam[:3, 3], atol=3e-3
    )


def test_robot_calibration_places_the_cameras(rendered: Path, stereo_result) -> None:
    truth, calib, _ = stereo_result
    # the rig's world pose is unknown before this step: start 20 cm and 5° off
    T_off = make_transform(
        rot_z(np.deg2rad(5.0)) @ rot_x(np.deg2rad(-3.0)), np.array([0.2, -0.1, 0.05])
    )
    moved = cal.RigCalibration(
        StereoRig(
            calib.rig.left.replace(T_world_cam=T_off @ calib.rig.left.T_world_cam),
            calib.rig.right.replace(T_world_cam=T_off @ calib.rig.right.T_world_cam),
        )
    )
    samples = cal.load_robot_samples(rendered / "robot_samples.csv")
    placed, summary = cal.calibrate_robot_samples(moved, samples, Settings().ball.radius_m)
    assert summary["robot"]["rms_m"] < 2e-3
    # what matters: balls in the work zone triangulate where they are
    p = np.random.default_rng(0).uniform((0.25, -0.25, 0.3), (0.75, 0.25, 0.7), (200, 3))
    px = truth.project(p)
    tri = Triangulator(placed.rig)
    err = [
        np.linalg.norm(tri.from_pixels(px[0, k], px[1, k]).p_world - p[k]) for k in range(len(p))
    ]
    assert np.sqrt(np.mean(np.square(err))) < 2e-3
    for est, cam in zip(placed.rig.cameras, truth.cameras, strict=True):
        assert np.linalg.norm(est.T_world_cam[:3, 3] - cam.T_world_cam[:3, 3]) < 0.01
        R_err = est.T_world_cam[:3, :3].T @ cam.T_world_cam[:3, :3]
        assert np.degrees(np.arccos(np.clip((np.trace(R_err) - 1) / 2, -1, 1))) < 0.3


def test_rigid_fit_recovers_random_transforms(rng: np.random.Generator) -> None:
    for _ in range(20):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0, np.pi)
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        T = make_transform(R, rng.normal(size=3))
        a = rng.normal(size=(8, 3))
        b = a @ R.T + T[:3, 3]
        est, rms = fit_rigid_transform(a, b)
        np.testing.assert_allclose(est, T, atol=1e-9)
        assert rms < 1e-9
    with pytest.raises(CalibrationError, match="collinear"):
        line = np.outer(np.arange(5.0), [1.0, 2.0, 3.0])
        fit_rigid_transform(line, line)
    with pytest.raises(CalibrationError, match="at least 3"):
        fit_rigid_transform(np.zeros((2, 3)), np.zeros((2, 3)))


def test_file_round_trip_and_settings(tmp_path: Path, stereo_result) -> None:
    _, calib, _ = stereo_result
    path = cal.save_calibration(tmp_path / "c.json", calib)
    loaded = cal.load_calibration(path)
    for a, b in zip(loaded.rig.cameras, calib.rig.cameras, strict=True):
        np.testing.assert_allclose(a.K, b.K)
        np.testing.assert_allclose(a.T_world_cam, b.T_world_cam)
    rig_s = Settings().camera_rig.model_copy(update={"calibration_file": path})
    settings = cal.settings_with_calibration(Settings().model_copy(update={"camera_rig": rig_s}))
    rig = StereoRig.from_settings(settings.camera_rig)
    p = np.array([[1.0, 0.0, 1.0], [3.0, 0.3, 2.0], [0.5, -0.2, 0.45]])
    np.testing.assert_allclose(rig.project(p), calib.rig.project(p), atol=1e-8)
    assert cal.settings_with_calibration(Settings()) == Settings()  # no file: unchanged


def _valid_doc(stereo_result) -> dict:
    return stereo_result[1].to_json()


@pytest.mark.parametrize(
    ("mutate", "message"),
    [
        (lambda d: d.update(format="other"), "'format' must be"),
        (lambda d: d.update(version=7), "unsupported version"),
        (lambda d: d.update(image_size=[640]), "image_size"),
        (lambda d: d["cameras"].pop(), "two cameras"),
        (lambda d: d["cameras"][0].update(K=[[1, 2], [3, 4]]), r"cameras\[0\]\.K: expected shape"),
        (lambda d: d["cameras"][1]["K"].__setitem__(0, [-5.0, 0.0, 320.0]), r"cameras\[1\]\.K"),
        (lambda d: d["cameras"][0].update(dist=[0.1, "x", 0, 0, 0]), r"dist"),
        (lambda d: d["cameras"][0]["T_world_cam"][0].__setitem__(0, 2.0), "not a rigid transform"),
        (lambda d: d["cameras"][1].update(name=d["cameras"][0]["name"]), "distinct names"),
        (lambda d: d["cameras"][0].update(K=[[float("nan")] * 3] * 3), "NaN"),
    ],
)
def test_bad_calibration_files_are_refused_with_the_field(
    tmp_path: Path, stereo_result, mutate, message
) -> None:
    doc = _valid_doc(stereo_result)
    mutate(doc)
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    with pytest.raises(cal.CalibrationFileError, match=message):
        cal.load_calibration(path)


def test_unreadable_inputs(tmp_path: Path) -> None:
    with pytest.raises(cal.CalibrationFileError, match="not found"):
        cal.load_calibration(tmp_path / "missing.json")
    (tmp_path / "x.json").write_text("{not json")
    with pytest.raises(cal.CalibrationFileError, match="not valid JSON"):
        cal.load_calibration(tmp_path / "x.json")
    (tmp_path / "fake.png").write_bytes(b"\x89PNG but not really")
    with pytest.raises(cal.CalibrationFileError, match="not an image"):
        cal.load_image(tmp_path / "fake.png", (640, 480))
    with pytest.raises(cal.CalibrationFileError, match="no such file"):
        cal.image_paths([tmp_path / "nowhere"])
    csv = tmp_path / "s.csv"
    csv.write_text("x,y\n1,2\n")
    with pytest.raises(cal.CalibrationFileError, match="header must be"):
        cal.load_robot_samples(csv)
    csv.write_text(",".join(cal.ROBOT_COLUMNS) + "\n" + ",".join(["1"] * 9 + ["abc"]) + "\n")
    with pytest.raises(cal.CalibrationFileError, match="line 2: not all values are numbers"):
        cal.load_robot_samples(csv)


def test_wrong_image_size_is_refused(tmp_path: Path, rendered: Path) -> None:
    import cv2

    small = tmp_path / "small.png"
    cv2.imwrite(str(small), np.zeros((100, 120), np.uint8))
    with pytest.raises(cal.CalibrationFileError, match="120x100, expected 640x480"):
        cal.load_image(small, (640, 480))


def test_calibrate_commands(
    tmp_path: Path, rendered: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    target = tmp_path / "rig.json"
    common = ["--board", "9x6", "--square", str(SQUARE), "--calibration", str(target)]
    assert (
        main(
            [
                "calibrate",
                "intrinsics",
                "--camera",
                "left",
                "--images",
                str(rendered / "left"),
                *common,
            ]
        )
        == 0
    )
    assert "calibrate intrinsics left" in capsys.readouterr().out
    assert cal.load_calibration(target).rms_px[0] is not None
    out_json = tmp_path / "robot.json"
    assert (
        main(
            [
                "calibrate",
                "robot",
                "--samples",
                str(rendered / "robot_samples.csv"),
                "--calibration",
                str(target),
                "--json",
                str(out_json),
            ]
        )
        == 0
    )
    assert json.loads(out_json.read_text())["robot"]["rms_m"] < 2e-3
    # errors end with a message and exit code 2, not a traceback
    assert (
        main(
            [
                "calibrate",
                "intrinsics",
                "--camera",
                "middle",
                "--images",
                str(rendered / "left"),
                *common,
            ]
        )
        == 2
    )
    assert "expected one of left, right" in capsys.readouterr().err
    assert (
        main(
            [
                "calibrate",
                "stereo",
                "--left",
                str(rendered / "left"),
                "--right",
                str(_images(rendered / "right")[0]),
                *common,
            ]
        )
        == 2
    )
    assert "must pair up" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["calibrate", "intrinsics", "--camera", "left", "--images", "x", "--board", "9by6"])


def test_dashboard_entry_points(tmp_path: Path, rendered: Path) -> None:
    by_camera = {"left": _images(rendered / "left")[:6], "right": _images(rendered / "right")[:5]}
    result = cal.calibrate_from_images(Settings(), by_camera, (9, 6, SQUARE), tmp_path)
    assert result["stereo"] is None  # unequal counts: intrinsics only
    assert [c["camera"] for c in result["cameras"]] == ["left", "right"]
    json.dumps(result)  # the job result must be JSON
    # paired in upload order: touch the files so the order is the names' order
    for name in ("left", "right"):
        for k, p in enumerate(_images(rendered / name)):
            os.utime(p, ns=(10**18 + k, 10**18 + k))
    both = {n: _images(rendered / n) for n in ("left", "right")}
    result = cal.calibrate_from_images(Settings(), both, (9, 6, SQUARE), tmp_path)
    assert abs(result["baseline_m"] - 1.0) < 1e-3
    written = cal.apply_calibration(Settings(), result, tmp_path)
    assert written == tmp_path / "calibration.json"
    assert cal.load_calibration(written).stereo["baseline_m"] == pytest.approx(result["baseline_m"])


def test_calibration_parser_only_raises_its_own_error(
    stereo_result, rng: np.random.Generator
) -> None:
    """Random damage to a valid document: a clear CalibrationFileError or a valid result."""
    junk = [None, "x", -1, 0, 1e309, [], {}, [1, 2, 3], {"a": 1}, True, [[1, 2, 3]] * 3]
    for _ in range(300):
        doc = json.loads(json.dumps(_valid_doc(stereo_result)))
        node, parent, key = doc, None, None
        for _depth in range(int(rng.integers(1, 4))):
            keys = list(node.keys()) if isinstance(node, dict) else list(range(len(node)))
            if not keys:
                break
            parent, key = node, keys[int(rng.integers(len(keys)))]
            if not isinstance(node[key], dict | list) or rng.random() < 0.3:
                break
            node = node[key]
        if parent is not None:
            parent[key] = junk[int(rng.integers(len(junk)))]
        try:
            cal.calibration_from_json(doc)
        except cal.CalibrationFileError:
            pass
