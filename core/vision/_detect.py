"""Ball detection in one mono8 image (paper Sec. III-A).

Fixed threshold → external contours → shape checks from the blob's pixel moments (area,
aspect of the second moments, skewness of the third, not touching the image border) →
closest to a reference pixel when several remain. The centre is the intensity-weighted
mean over the blob's pixels (contour vertices are integers and would quantise it).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from ..settings import CameraRigSettings

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]


@dataclass(frozen=True)
class DetectorConfig:
    """Thresholds of the detector; see ``CameraRigSettings`` for the meaning of each."""

    threshold_dn: int = 100
    min_area_px: float = 6.0
    max_area_px: float = 1500.0
    max_aspect: float = 2.5
    max_skewness: float = 0.3
    roi_half_px: int = 40

    @classmethod
    def from_settings(cls, rig: CameraRigSettings) -> DetectorConfig:
        return cls(
            threshold_dn=rig.threshold_dn,
            min_area_px=rig.min_blob_area_px,
            max_area_px=rig.max_blob_area_px,
            max_aspect=rig.max_blob_aspect,
            max_skewness=rig.max_blob_skewness,
            roi_half_px=rig.roi_half_px,
        )


@dataclass(frozen=True)
class Blob:
    """One bright blob: sub-pixel centre (2,) px, pixel area, shape figures, peak level."""

    centre_px: FloatArray
    area_px: float
    aspect: float
    skewness: float
    peak_dn: int


_DIRECTIONS = np.array(
    [(math.cos(a), math.sin(a)) for a in np.linspace(0.0, math.pi, 8, endpoint=False)]
)


@numba.njit(cache=True)
def _blob_figures(image, x0, y0, x1, y1, threshold, floor_dn, directions):  # pragma: no cover
    """One pass over a blob's box ``image[y0:y1, x0:x1]``.

    Shape from the pixels above ``threshold`` (area, aspect = major/minor standard
    deviation, largest |skewness| over ``directions``); centre weighted by
    ``max(I - floor, 0)`` over a one-pixel wider box (the soft edge below the threshold
    counts symmetrically). Returns (area, aspect, skew, cx, cy, peak); cx < 0 if empty.
    """
    h, w = image.shape
    n = 0.0
    sx = sy = sxx = syy = sxy = 0.0
    for y in range(y0, y1):
        for x in range(x0, x1):
            if image[y, x] > threshold:
                n += 1.0
                sx += x
                sy += y
    if n == 0.0:
        return 0.0, np.inf, np.inf, -1.0, -1.0, 0
    mx, my = sx / n, sy / n
    m30 = m21 = m12 = m03 = 0.0
    for y in range(y0, y1):
        for x in range(x0, x1):
            if image[y, x] > threshold:
                dx, dy = x - mx, y - my
                sxx += dx * dx
                syy += dy * dy
                sxy += dx * dy
                m30 += dx * dx * dx
                m21 += dx * dx * dy
                m12 += dx * dy * dy
                m03 += dy * dy * dy
    mu20, mu02, mu11 = sxx / n, syy / n, sxy / n
    half_trace = 0.5 * (mu20 + mu02)
    root = math.sqrt(max(0.25 * (mu20 - mu02) ** 2 + mu11 * mu11, 0.0))
    # a single pixel has zero spread; add 1/12 (the variance of a unit box)
    aspect = math.sqrt(
        (half_trace + root + 1.0 / 12.0) / (max(half_trace - root, 0.0) + 1.0 / 12.0)
    )
    skew = 0.0
    for k in range(directions.shape[0]):
        c, s = directions[k, 0], directions[k, 1]
        var = c * c * mu20 + 2.0 * c * s * mu11 + s * s * mu02 + 1.0 / 12.0
        third = (
            c * c * c * m30 + 3.0 * c * c * s * m21 + 3.0 * c * s * s * m12 + s * s * s * m03
        ) / n
        skew = max(skew, abs(third) / var**1.5)
    total = cx = cy = 0.0
    peak = 0
    for y in range(max(y0 - 1, 0), min(y1 + 1, h)):
        for x in range(max(x0 - 1, 0), min(x1 + 1, w)):
            v = image[y, x]
            if v > peak:
                peak = v
            wgt = v - floor_dn
            if wgt > 0.0:
                total += wgt
                cx += wgt * x
                cy += wgt * y
    if total <= 0.0:
        return n, aspect, skew, -1.0, -1.0, peak
    return n, aspect, skew, cx / total, cy / total, peak


def find_blobs(
    image: ImageU8,
    config: DetectorConfig,
    roi: tuple[int, int, int, int] | None = None,
) -> list[Blob]:
    """Every blob in ``image`` (H, W) uint8 that passes the shape checks.

    ``roi = (x0, y0, x1, y1)`` (pixels, end exclusive) restricts the search; centres are
    always in full-image pixels.
    """
    h_img, w_img = image.shape
    x0, y0, x1, y1 = (0, 0, w_img, h_img) if roi is None else roi
    x0, y0 = max(0, x0), max(0, y0)
    x1, y1 = min(w_img, x1), min(h_img, y1)
    if x1 - x0 < 3 or y1 - y0 < 3:
        return []
    view = image[y0:y1, x0:x1]
    if int(view.max()) <= config.threshold_dn:
        return []  # nothing above the threshold (the ball out of view): a third of the cost
    _, binary = cv2.threshold(view, config.threshold_dn, 255, cv2.THRESH_BINARY)
    contours, _ = cv2.findContours(binary, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    # weights start halfway to the threshold so the soft edge counts symmetrically
    floor_dn = 0.5 * config.threshold_dn
    blobs: list[Blob] = []
    for contour in contours:
        bx, by, bw, bh = cv2.boundingRect(contour)
        if bw * bh < config.min_area_px or bw * bh > 4.0 * config.max_area_px:
            continue
        if bx <= 0 or by <= 0 or bx + bw >= x1 - x0 or by + bh >= y1 - y0:
            continue  # cut by the window's edge: the centre would be biased
        gx, gy = bx + x0, by + y0  # bounding box in full-image pixels
        area, aspect, skew, cx, cy, peak = _blob_figures(
            image, gx, gy, gx + bw, gy + bh, config.threshold_dn, floor_dn, _DIRECTIONS
        )
        if not config.min_area_px <= area <= config.max_area_px:
            continue
        if aspect > config.max_aspect or skew > config.max_skewness or cx < 0.0:
            continue
        blobs.append(Blob(np.array([cx, cy]), float(area), float(aspect), float(skew), int(peak)))
    return blobs


def roi_around(px: FloatArray, half_px: int) -> tuple[int, int, int, int]:
    """Square search window ``(x0, y0, x1, y1)`` centred on a pixel (2,)."""
    cx, cy = int(round(float(px[0]))), int(round(float(px[1])))
    return cx - half_px, cy - half_px, cx + half_px + 1, cy + half_px + 1


def closest_blob(blobs: list[Blob], reference_px: FloatArray | None) -> Blob | None:
    """The blob nearest ``reference_px`` (2,); without a reference the largest one."""
    if not blobs:
        return None
    if reference_px is None or not np.all(np.isfinite(reference_px)):
        return max(blobs, key=lambda b: b.area_px)
    return min(blobs, key=lambda b: float(np.sum((b.centre_px - reference_px) ** 2)))


def detect_ball(
    image: ImageU8,
    config: DetectorConfig,
    hint_px: FloatArray | None = None,
) -> Blob | None:
    """The ball in one image: search the ROI around ``hint_px`` (2,) first, then the whole
    frame; the blob closest to the hint wins."""
    if hint_px is not None and np.all(np.isfinite(hint_px)):
        blobs = find_blobs(image, config, roi_around(hint_px, config.roi_half_px))
        if blobs:
            return closest_blob(blobs, hint_px)
    return closest_blob(find_blobs(image, config), hint_px)
