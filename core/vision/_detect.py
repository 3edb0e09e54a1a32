"""Ball detection in one mono8 image (paper Sec. III-A).

Fixed threshold → external contours → shape checks from the blob's pixel moments (area,
aspect of the second moments, skewness of the third, not touching the image border) →
closest to a reference pixel when several remain. The centre is the intensity-weighted
mean over the blob's pixels (contour vertices are integers and would quantise it).

Two implementations of the same blobs: OpenCV's ``threshold`` + ``findContours``
(``RETR_EXTERNAL``) over a whole frame, and for a search window one compiled pass
(:func:`_window_blobs`) that labels the window's 8-connected bright components and keeps
those not inside another's hole, exactly the outer contours OpenCV returns
(``tests/test_vision.py`` compares the two). A window is a few thousand pixels, where
OpenCV's calls and the Python around them cost about twice as much (measured warm on a
rendered ball's 81 × 81 window: 44 against 23 µs, 16 of them the compiled pass).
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


# the compiled window pass serves windows up to this many pixels (its label planes and
# flood stack are allocated per call); larger ones, and whole frames, go to OpenCV
WINDOW_MAX_PX = 160 * 160


@numba.njit(cache=True)
def _flood(lab, bright, y, x, label, eight, stack):  # pragma: no cover - compiled
    """Give ``label`` to the component of ``(y, x)`` in the padded planes: bright pixels
    8-connected if ``eight``, else dark ones 4-connected. Returns its box (x0, y0, x1, y1)
    in padded pixels, end exclusive."""
    h, w = lab.shape
    lab[y, x] = label
    stack[0, 0], stack[0, 1] = y, x
    top = 1
    bx0, by0, bx1, by1 = x, y, x + 1, y + 1
    while top > 0:
        top -= 1
        cy, cx = stack[top, 0], stack[top, 1]
        for dy in range(-1, 2):
            ny = cy + dy
            if ny < 0 or ny >= h:
                continue
            for dx in range(-1, 2):
                if dx == 0 and dy == 0:
                    continue
                if not eight and dx != 0 and dy != 0:
                    continue
                nx = cx + dx
                if nx < 0 or nx >= w or lab[ny, nx] != 0 or bright[ny, nx] != eight:
                    continue
                lab[ny, nx] = label
                stack[top, 0], stack[top, 1] = ny, nx
                top += 1
                bx0, by0 = min(bx0, nx), min(by0, ny)
                bx1, by1 = max(bx1, nx + 1), max(by1, ny + 1)
    return bx0, by0, bx1, by1


@numba.njit(cache=True)
def _window_blobs(
    image, x0, y0, x1, y1, threshold, min_box, max_box, floor_dn, directions
):  # pragma: no cover - compiled
    """The blobs of ``image[y0:y1, x0:x1]`` as OpenCV finds them there (threshold, outer
    contours of 8-connected components, their bounding boxes), before the shape checks:
    rows ``(area, aspect, skew, cx, cy, peak)`` in full-image pixels, for boxes of
    ``min_box..max_box`` pixels not touching the window's edge.

    The window is padded with one dark pixel all round (as ``findContours`` pads). The
    dark pixels 4-connected to the padding are the outside; a component is external when
    the dark pixel left of its first pixel in raster order is outside (that pixel is dark,
    and it lies in the region that surrounds the component: a hole of the component itself
    would need the component above it, and the first pixel is in its top row). Only a
    component whose box lies strictly inside another's can be in a hole, so the outside is
    flooded only when there is one."""
    h, w = y1 - y0 + 2, x1 - x0 + 2
    bright = np.zeros((h, w), np.bool_)
    lit = np.empty((h * w, 2), np.int32)  # the bright pixels (padded), in raster order
    n_bright = 0
    for y in range(y0, y1):
        for x in range(x0, x1):
            if image[y, x] > threshold:
                bright[y - y0 + 1, x - x0 + 1] = True
                lit[n_bright, 0], lit[n_bright, 1] = y - y0 + 1, x - x0 + 1
                n_bright += 1
    if n_bright == 0:
        return np.empty((0, 6))
    lab = np.zeros((h, w), np.int32)
    stack = np.empty((n_bright, 2), np.int32)
    boxes = np.empty((n_bright, 6), np.int64)  # x0, y0, x1, y1 (padded), first pixel y, x
    n = 0
    for i in range(n_bright):
        y, x = lit[i, 0], lit[i, 1]
        if lab[y, x] == 0:
            bx0, by0, bx1, by1 = _flood(lab, bright, y, x, n + 1, True, stack)
            boxes[n, 0], boxes[n, 1], boxes[n, 2], boxes[n, 3] = bx0, by0, bx1, by1
            boxes[n, 4], boxes[n, 5] = y, x
            n += 1
    out = np.empty((n, 6))
    k = 0
    outside = False
    for i in range(n):
        bx0, by0, bx1, by1 = boxes[i, 0], boxes[i, 1], boxes[i, 2], boxes[i, 3]
        bw, bh = bx1 - bx0, by1 - by0
        if bw * bh < min_box or bw * bh > max_box:
            continue
        if bx0 <= 1 or by0 <= 1 or bx1 >= w - 1 or by1 >= h - 1:
            continue  # cut by the window's edge: the centre would be biased
        enclosed = False
        for j in range(n):
            if (
                boxes[j, 0] < bx0 and boxes[j, 1] < by0
                and boxes[j, 2] > bx1 and boxes[j, 3] > by1
            ):  # fmt: skip
                enclosed = True
                break
        if enclosed:
            if not outside:  # the dark region of the padding, once
                _flood(lab, bright, 0, 0, -1, False, np.empty((h * w, 2), np.int32))
                outside = True
            if lab[boxes[i, 4], boxes[i, 5] - 1] != -1:
                continue  # inside another component's hole: not an outer contour
        gx, gy = bx0 - 1 + x0, by0 - 1 + y0  # the box in full-image pixels
        area, aspect, skew, cx, cy, peak = _blob_figures(
            image, gx, gy, gx + bw, gy + bh, threshold, floor_dn, directions
        )
        out[k, 0], out[k, 1], out[k, 2] = area, aspect, skew
        out[k, 3], out[k, 4], out[k, 5] = cx, cy, peak
        k += 1
    return out[:k]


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
    if roi is not None and (x1 - x0) * (y1 - y0) <= WINDOW_MAX_PX:
        return _compiled_blobs(image, config, x0, y0, x1, y1)
    return _contour_blobs(image, config, x0, y0, x1, y1)


def _compiled_blobs(
    image: ImageU8, config: DetectorConfig, x0: int, y0: int, x1: int, y1: int
) -> list[Blob]:
    """The blobs of the window ``[x0, x1) × [y0, y1)`` (inside the image), one compiled pass."""
    rows = _window_blobs(  # the numbers' types fixed: one compiled signature per image type
        image, int(x0), int(y0), int(x1), int(y1), int(config.threshold_dn),
        float(config.min_area_px), 4.0 * config.max_area_px, 0.5 * config.threshold_dn,
        _DIRECTIONS,
    )  # fmt: skip
    return [
        Blob(np.array([cx, cy]), area, aspect, skew, int(peak))
        for area, aspect, skew, cx, cy, peak in rows.tolist()
        if _passes(config, area, aspect, skew, cx)
    ]


def _contour_blobs(
    image: ImageU8, config: DetectorConfig, x0: int, y0: int, x1: int, y1: int
) -> list[Blob]:
    """The same blobs through OpenCV's threshold and outer contours."""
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
        if not _passes(config, area, aspect, skew, cx):
            continue
        blobs.append(Blob(np.array([cx, cy]), float(area), float(aspect), float(skew), int(peak)))
    return blobs


def _passes(config: DetectorConfig, area: float, aspect: float, skew: float, cx: float) -> bool:
    """The shape checks on a blob's figures (``cx < 0``: no weight above the floor)."""
    return (
        config.min_area_px <= area <= config.max_area_px
        and aspect <= config.max_aspect
        and skew <= config.max_skewness
        and cx >= 0.0
    )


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
