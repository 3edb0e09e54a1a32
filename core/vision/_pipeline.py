"""Two images → one triangulated ball position: detection, undistortion, triangulation."""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from ..settings import CameraRigSettings
from ._camera import StereoRig
from ._detect import Blob, DetectorConfig, find_blobs, roi_around
from ._triangulate import Triangulator

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]

# candidates per image tried against each other; the ball plus a few distractors
_MAX_CANDIDATES = 4


@dataclass(frozen=True)
class StereoMeasurement:
    """One ball position from a stereo pair, world frame.

    ``p_world`` (3,) m; ``cov`` (3, 3) m² for the configured centroid noise;
    ``residual_px`` the larger per-camera reprojection error after refinement (a pair that
    does not belong together has a large one); ``px_left``/``px_right`` (2,) the distorted
    pixel centres; ``blob_left``/``blob_right`` the blob figures (None on the pixel path).
    """

    p_world: FloatArray
    cov: FloatArray
    residual_px: float
    px_left: FloatArray
    px_right: FloatArray
    blob_left: Blob | None = None
    blob_right: Blob | None = None


class StereoPipeline:
    """Stateful only in the last accepted pixel per camera (used when no hint is given)."""

    def __init__(
        self, rig: StereoRig, settings: CameraRigSettings, ball_radius_m: float = 0.020
    ) -> None:
        self.rig = rig
        self.config = DetectorConfig.from_settings(settings)
        self.centroid_std_px = settings.centroid_std_px
        self.max_residual_px = settings.max_residual_px
        self.max_area_ratio = settings.max_area_ratio
        self.ball_radius_m = ball_radius_m
        self.triangulator = Triangulator(rig)
        self._last_px: tuple[FloatArray, FloatArray] | None = None
        self._blank = (settings.height, settings.width, settings.background_dn)
        # per camera, for the size check: the depth row of T_cam_world and fx, as floats
        self._depth_rows = [
            (tuple(cam.T_cam_world[2].tolist()), float(cam.K[0, 0])) for cam in rig.cameras
        ]

    def warm_up(self, p_world: FloatArray) -> None:
        """Process a ball drawn at ``p_world`` (3,), so every compiled kernel of detection
        (the whole frame's and the search window's), undistortion, triangulation and the
        size check is loaded (a blank image skips them), for writable and read-only images
        (cameras hand over read-only buffers: another compiled type). Forgets the
        detection afterwards."""
        h, w, background = self._blank
        images = []
        for cam in self.rig.cameras:
            img = np.full((h, w), background, dtype=np.uint8)
            u, v, z = cam.project_one(p_world)
            if z > 0.0:
                r_px = max(2, round(cam.K[0, 0] * self.ball_radius_m / z))
                cv2.circle(img, (round(u), round(v)), r_px, 255, -1)
            images.append(img)
        for writable in (True, False):
            for img in images:
                img.flags.writeable = writable
            self.reset()  # no last detection: the whole frame is searched
            self.process(*images)
            self.process(*images, hint_world=p_world)
        self.reset()

    def reset(self) -> None:
        """Forget the last detection (a new throw)."""
        self._last_px = None

    def _candidates(self, image: ImageU8, ref_px: FloatArray | None) -> list[Blob]:
        blobs: list[Blob] = []
        if ref_px is not None:
            blobs = find_blobs(image, self.config, roi_around(ref_px, self.config.roi_half_px))
        if not blobs:
            blobs = find_blobs(image, self.config)
        if len(blobs) < 2:
            return blobs
        if ref_px is not None:
            rx, ry = float(ref_px[0]), float(ref_px[1])
            blobs.sort(key=lambda b: (b.centre_px[0] - rx) ** 2 + (b.centre_px[1] - ry) ** 2)
        else:
            blobs.sort(key=lambda b: -b.area_px)
        return blobs[:_MAX_CANDIDATES]

    def _measure(
        self, px_left: FloatArray, px_right: FloatArray, blobs: tuple[Blob | None, Blob | None]
    ) -> StereoMeasurement | None:
        tri = self.triangulator.from_pixels(px_left, px_right)
        if tri is None:
            return None
        return StereoMeasurement(
            tri.p_world,
            tri.cov_unit * self.centroid_std_px**2,
            tri.residual_px,
            np.asarray(px_left, dtype=np.float64),
            np.asarray(px_right, dtype=np.float64),
            blobs[0],
            blobs[1],
        )

    def _sizes_plausible(self, p_world: FloatArray, blobs: tuple[Blob, Blob]) -> bool:
        """Each blob's area against the ball's projected area at the triangulated depth,
        and the two cameras' against each other: a ball merged with a reflection in one
        image, or a reflection paired by chance, fails (rendered balls stay within ±30 %)."""
        ratios = []
        x, y, z = p_world.tolist()
        for ((a, b, c, d), fx), blob in zip(self._depth_rows, blobs, strict=True):
            depth = a * x + b * y + c * z + d  # the camera-frame z of the point
            if not depth > 0.0:
                return False  # not in front of this camera: no size to compare
            r_px = fx * self.ball_radius_m / depth
            ratios.append(blob.area_px / (math.pi * r_px * r_px))
        lo, hi = 1.0 / self.max_area_ratio, self.max_area_ratio
        return all(lo <= r <= hi for r in ratios) and lo <= ratios[0] / ratios[1] <= hi

    def process(
        self, left: ImageU8, right: ImageU8, hint_world: FloatArray | None = None
    ) -> StereoMeasurement | None:
        """Detect in both (H, W) uint8 images, searching around the projection of
        ``hint_world`` (3,) first (else around the last detection), and triangulate.

        Several candidates per image are paired by the smallest reprojection residual;
        None when no pair is within ``max_residual_px`` (never a wrong pairing).
        """
        refs: tuple[FloatArray | None, FloatArray | None]
        hint = None if hint_world is None else np.asarray(hint_world, dtype=np.float64)
        if hint is not None and all(math.isfinite(v) for v in hint.reshape(-1).tolist()):
            uvz = [cam.project_one(hint) for cam in self.rig.cameras]
            refs = tuple(None if z <= 0.0 else np.array([u, v]) for u, v, z in uvz)  # type: ignore[assignment]
        elif self._last_px is not None:
            refs = self._last_px
        else:
            refs = (None, None)
        cand_l = self._candidates(left, refs[0])
        cand_r = self._candidates(right, refs[1])
        best: StereoMeasurement | None = None
        for bl in cand_l:
            for br in cand_r:
                m = self._measure(bl.centre_px, br.centre_px, (bl, br))
                if m is None or m.residual_px > self.max_residual_px:
                    continue
                if not self._sizes_plausible(m.p_world, (bl, br)):
                    continue
                if best is None or m.residual_px < best.residual_px:
                    best = m
            if best is not None:
                break  # candidates are ordered by closeness: the nearest consistent pair wins
        if best is not None:
            self._last_px = (best.px_left, best.px_right)
        return best

    def from_pixels(self, px_left: FloatArray, px_right: FloatArray) -> StereoMeasurement | None:
        """The fast path: (2,) distorted pixel centres per camera → measurement.

        None when the rays meet behind a camera; the residual is reported, not gated.
        """
        return self._measure(px_left, px_right, (None, None))
