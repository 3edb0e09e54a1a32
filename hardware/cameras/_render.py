"""Rendering what the simulated cameras see: the ball, distractors, chessboards.

The ball is a bright soft-edged disc of its projected size at the distorted projection of
its centre, averaged over sub-exposure samples (motion smear), on a dark background with
Gaussian sensor noise.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from core.frames import look_at, rot_x, rot_y
from core.vision import PinholeCamera, camera_to_pixel, undistort_point

FloatArray = npt.NDArray[np.float64]
ImageU8 = npt.NDArray[np.uint8]

# width of the disc's soft edge, px (lens blur + pixel footprint)
_EDGE_PX = 1.2
_NOISE_BANK = 4
_NOISE_PAD = 64


@dataclass(frozen=True)
class Distractor:
    """A static bright reflection: ``kind`` "glint" (tiny disc), "streak" (thin line) or
    "wedge" (ball-sized triangle); ``flicker`` the chance it is absent in a frame."""

    kind: str
    centre_px: FloatArray
    size_px: float
    angle_rad: float
    level_dn: float
    flicker: float


def make_distractors(
    rng: np.random.Generator, width: int, height: int, count: int = 9
) -> tuple[Distractor, ...]:
    """A fixed set of reflections per camera: glints, streaks and wedges in turn."""
    kinds = ["glint", "streak", "wedge"]
    out = []
    for k in range(count):
        kind = kinds[k % 3]
        size = {
            "glint": rng.uniform(0.5, 0.9),
            "streak": rng.uniform(18, 45),
            "wedge": rng.uniform(6, 9),
        }[kind]
        out.append(
            Distractor(
                kind,
                np.array([rng.uniform(20, width - 20), rng.uniform(20, height - 20)]),
                float(size),
                float(rng.uniform(0, np.pi)),
                float(rng.uniform(170, 240)),
                float(rng.uniform(0.0, 0.4)),
            )
        )
    return tuple(out)


def _patch_coords(cx: float, cy: float, half: float, width: int, height: int):
    x0, x1 = max(int(cx - half), 0), min(int(cx + half) + 2, width)
    y0, y1 = max(int(cy - half), 0), min(int(cy + half) + 2, height)
    if x0 >= x1 or y0 >= y1:
        return None
    xs = np.arange(x0, x1, dtype=np.float64)
    ys = np.arange(y0, y1, dtype=np.float64)
    return x0, y0, x1, y1, xs[None, :], ys[:, None]


def _draw_distractor(acc: FloatArray, d: Distractor) -> None:
    h, w = acc.shape
    half = d.size_px + 3.0
    pc = _patch_coords(d.centre_px[0], d.centre_px[1], half, w, h)
    if pc is None:
        return
    x0, y0, x1, y1, X, Y = pc
    dx, dy = X - d.centre_px[0], Y - d.centre_px[1]
    c, s = np.cos(d.angle_rad), np.sin(d.angle_rad)
    u, v = c * dx + s * dy, -s * dx + c * dy  # distractor frame
    if d.kind == "glint":
        dist = np.hypot(dx, dy) - d.size_px
    elif d.kind == "streak":
        dist = np.maximum(np.abs(u) - 0.5 * d.size_px, np.abs(v) - 0.7)
    else:  # wedge: triangle with apex at +u, base at -u
        r = d.size_px
        dist = np.maximum(-u - 0.5 * r, np.abs(v) - 0.5 * (0.5 * r - u))
    cover = np.clip(0.5 - dist / _EDGE_PX, 0.0, 1.0)
    np.maximum(acc[y0:y1, x0:x1], d.level_dn * cover, out=acc[y0:y1, x0:x1])  # DN above bg


# beyond r + 0.5·edge from a sample's centre its soft disc is exactly 0, within
# r - 0.5·edge exactly 1; the kernel skips the square root there, with this much margin
_EXACT_MARGIN_PX = 0.1


@numba.njit(cache=True)
def _ball_pixels(pc, pcx, pcy, K, dist, centres, radii):  # pragma: no cover - compiled
    """Camera-frame ball centres and their edge points along the camera's x and y axes →
    (K, 2) pixel centres and (K,) radii, as ``CameraRenderer.ball_samples_px``."""
    for i in range(pc.shape[0]):
        u, v = camera_to_pixel(pc[i, 0], pc[i, 1], pc[i, 2], K, dist)
        ux, vx = camera_to_pixel(pcx[i, 0], pcx[i, 1], pcx[i, 2], K, dist)
        uy, vy = camera_to_pixel(pcy[i, 0], pcy[i, 1], pcy[i, 2], K, dist)
        centres[i, 0] = u
        centres[i, 1] = v
        ax, bx = ux - u, vx - v
        ay, by = uy - u, vy - v
        radii[i] = 0.5 * (math.sqrt(ax * ax + bx * bx) + math.sqrt(ay * ay + by * by))


@numba.njit(cache=True)
def _ball_layer(acc, centres, radii, level_above_bg, edge_px):  # pragma: no cover
    """The ball's layer into ``acc`` (max): the soft discs of the samples averaged, over
    the patch around them. Returns the patch ``(x0, y0, x1, y1)`` (empty: nothing)."""
    h, w = acc.shape
    n = centres.shape[0]
    r_max = radii.max()
    lo_x, lo_y = centres[:, 0].min() - r_max - 3.0, centres[:, 1].min() - r_max - 3.0
    hi_x, hi_y = centres[:, 0].max() + r_max + 3.0, centres[:, 1].max() + r_max + 3.0
    # in floats first: a centre far outside the image must not overflow an integer
    x0 = int(max(math.floor(lo_x), 0.0))
    y0 = int(max(math.floor(lo_y), 0.0))
    x1 = int(min(math.ceil(hi_x) + 1.0, float(w)))
    y1 = int(min(math.ceil(hi_y) + 1.0, float(h)))
    if x0 >= x1 or y0 >= y1:
        return 0, 0, 0, 0
    cover = np.zeros((y1 - y0, x1 - x0))
    margin = 0.5 * edge_px + _EXACT_MARGIN_PX
    for i in range(n):  # samples in order: each pixel sums its terms in the same order
        cx, cy, r = centres[i, 0], centres[i, 1], radii[i]
        reach = r + margin
        reach2 = reach * reach
        inner = r - margin
        inner2 = inner * inner if inner > 0.0 else -1.0
        xa = int(min(max(math.floor(cx - reach), float(x0)), float(x1)))
        xb = int(min(max(math.floor(cx + reach) + 1.0, float(x0)), float(x1)))
        ya = int(min(max(math.floor(cy - reach), float(y0)), float(y1)))
        yb = int(min(max(math.floor(cy + reach) + 1.0, float(y0)), float(y1)))
        for y in range(ya, yb):
            dy = y - cy
            for x in range(xa, xb):
                dx = x - cx
                d2 = dx * dx + dy * dy
                if d2 >= reach2:
                    continue  # the term is exactly 0
                if d2 <= inner2:
                    cover[y - y0, x - x0] += 1.0
                else:
                    t = 0.5 + (r - math.hypot(dx, dy)) / edge_px
                    cover[y - y0, x - x0] += min(max(t, 0.0), 1.0)
    scale = level_above_bg / n
    for y in range(y0, y1):
        for x in range(x0, x1):
            v = np.float32(cover[y - y0, x - x0] * scale)
            if v > acc[y, x]:
                acc[y, x] = v
    return x0, y0, x1, y1


@numba.njit(cache=True)
def _out_pixel(a, noise, bg):  # pragma: no cover - compiled
    """``uint8(clip(a + bg + noise, 0, 255) + 0.5)``, all float32."""
    v = (a + bg) + noise  # float32 throughout, as the plain array expression
    if v < np.float32(0.0):
        v = np.float32(0.0)
    if v > np.float32(255.0):
        v = np.float32(255.0)
    return np.uint8(v + np.float32(0.5))


@numba.njit(cache=True)
def _render_kernel(
    out, noise, oy, ox, bg, acc, d_y, d_x, d_val, d_start, d_on, pc, pcx, pcy, K, dist, level
):  # pragma: no cover - compiled
    """``out`` holds the frame with nothing drawn. Draws the visible distractors (``d_on``;
    distractor ``j`` is pixels ``d_start[j]:d_start[j + 1]`` of ``d_y, d_x, d_val``) and
    the ball (camera-frame samples ``pc`` and edge points ``pcx``, ``pcy``; none: no ball)
    into the all-zero scratch ``acc``, recomputes the pixels they touch from the float
    noise crop at ``(oy, ox)``, and leaves ``acc`` all zero again."""
    for j in range(d_on.shape[0]):
        if d_on[j]:
            for t in range(d_start[j], d_start[j + 1]):
                y, x = d_y[t], d_x[t]
                if d_val[t] > acc[y, x]:
                    acc[y, x] = d_val[t]
    n = pc.shape[0]
    x0 = y0 = x1 = y1 = 0
    ball = n > 0
    for i in range(n):
        if not pc[i, 2] > 0.05:  # a sample (nearly) behind the camera: no ball
            ball = False
    if ball:
        centres = np.empty((n, 2))
        radii = np.empty(n)
        _ball_pixels(pc, pcx, pcy, K, dist, centres, radii)
        for i in range(n):
            if not (
                np.isfinite(centres[i, 0]) and np.isfinite(centres[i, 1]) and np.isfinite(radii[i])
            ):
                ball = False
        if ball:
            x0, y0, x1, y1 = _ball_layer(acc, centres, radii, level, _EDGE_PX)
    # every touched pixel from its final acc, then the scratch back to zero
    for j in range(d_on.shape[0]):
        if d_on[j]:
            for t in range(d_start[j], d_start[j + 1]):
                y, x = d_y[t], d_x[t]
                out[y, x] = _out_pixel(acc[y, x], noise[oy + y, ox + x], bg)
    for y in range(y0, y1):
        for x in range(x0, x1):
            out[y, x] = _out_pixel(acc[y, x], noise[oy + y, ox + x], bg)
    for j in range(d_on.shape[0]):
        if d_on[j]:
            for t in range(d_start[j], d_start[j + 1]):
                acc[d_y[t], d_x[t]] = 0.0
    for y in range(y0, y1):
        for x in range(x0, x1):
            acc[y, x] = 0.0


class CameraRenderer:
    """Renders one camera's mono8 image of the scene.

    Per pixel the image is ``uint8(clip(acc + background + noise, 0, 255) + 0.5)`` in
    float32, ``acc ≥ 0`` (DN above the background) the largest of the visible distractors'
    and the ball's layers, ``noise`` a crop at a random offset of a pre-drawn noise bank.
    Where ``acc`` is 0 (almost everywhere) that is a crop of a pre-computed uint8 bank, so
    a frame is that copy plus the few pixels the distractors and the ball touch,
    recomputed by one compiled kernel.
    """

    def __init__(
        self,
        camera: PinholeCamera,
        rng: np.random.Generator,
        noise_dn: float,
        background_dn: float,
        ball_level_dn: float,
        distractors: tuple[Distractor, ...] = (),
    ) -> None:
        self.camera = camera
        self.rng = rng
        self.background_dn = float(background_dn)
        self.ball_level_dn = float(ball_level_dn)
        self.distractors = distractors
        h, w = camera.height, camera.width
        # Gaussian noise for a full frame costs more than the whole detection; frames crop a
        # pre-drawn bank at random offsets instead (per-pixel statistics are unchanged)
        self._noise = rng.normal(0.0, noise_dn, size=(_NOISE_BANK, h + _NOISE_PAD, w + _NOISE_PAD))
        self._noise = self._noise.astype(np.float32)
        self._bg = np.float32(self.background_dn)
        # the frame where nothing is drawn (acc = 0), for every offset of the bank
        base = self._bg + self._noise
        np.clip(base, 0.0, 255.0, out=base)
        self._base = (base + 0.5).astype(np.uint8)
        # distractors are static: each one's layer once, as its non-zero pixels
        layer = np.zeros((h, w), dtype=np.float32)
        ys, xs, val, start = [np.zeros(0, np.intp)], [np.zeros(0, np.intp)], [], [0]
        for d in distractors:
            layer[:] = 0.0
            _draw_distractor(layer, d)
            y, x = np.nonzero(layer)
            ys.append(y)
            xs.append(x)
            val.append(layer[y, x])
            start.append(start[-1] + len(y))
        self._d_y, self._d_x = np.concatenate(ys), np.concatenate(xs)
        self._d_val = np.concatenate([np.zeros(0, np.float32), *val])
        self._d_start = np.array(start, dtype=np.intp)
        self._flicker = np.array([d.flicker for d in distractors], dtype=np.float64)
        self._acc = np.zeros((h, w), dtype=np.float32)  # scratch, all zero between frames
        self._lock = threading.Lock()  # one frame at a time: its draws and the scratch
        self._no_ball = np.zeros((0, 3))
        R = camera.T_world_cam[:3, :3]
        self._axes = (R[:, 0].copy(), R[:, 1].copy())

    def ball_samples_px(
        self, samples_world: FloatArray, radius_m: float
    ) -> tuple[FloatArray, FloatArray]:
        """(K, 3) ball centres over the exposure → (K, 2) pixel centres, (K,) radii px.
        The radius is measured through the lens model (distortion shrinks it at the edge)."""
        cam = self.camera
        R = cam.T_world_cam[:3, :3]
        centres = cam.project(samples_world)
        edge_x = cam.project(samples_world + radius_m * R[:, 0])
        edge_y = cam.project(samples_world + radius_m * R[:, 1])
        radii = 0.5 * (
            np.linalg.norm(edge_x - centres, axis=1) + np.linalg.norm(edge_y - centres, axis=1)
        )
        return centres, radii

    def render(self, samples_world: FloatArray | None, radius_m: float) -> ImageU8:
        """Image with the ball at the (K, 3) sub-exposure centres (None: no ball)."""
        with self._lock:
            return self._render(samples_world, radius_m)

    def _render(self, samples_world: FloatArray | None, radius_m: float) -> ImageU8:
        cam = self.camera
        h, w = cam.height, cam.width
        # one uniform per distractor, in order (the same draws as one rng.random() each)
        on = self.rng.random(len(self.distractors)) >= self._flicker
        pc = pcx = pcy = self._no_ball
        if samples_world is not None and len(samples_world):
            s = np.asarray(samples_world, dtype=np.float64)
            # camera-frame points as PinholeCamera.project has them (the kernel does the rest)
            pc = cam.to_cam(s)
            pcx = cam.to_cam(s + radius_m * self._axes[0])
            pcy = cam.to_cam(s + radius_m * self._axes[1])
        k = int(self.rng.integers(_NOISE_BANK))
        ox, oy = (int(v) for v in self.rng.integers(0, _NOISE_PAD, size=2))
        out = self._base[k, oy : oy + h, ox : ox + w].copy()
        _render_kernel(
            out,
            self._noise[k],
            oy,
            ox,
            self._bg,
            self._acc,
            self._d_y,
            self._d_x,
            self._d_val,
            self._d_start,
            on,
            pc,
            pcx,
            pcy,
            cam.K,
            cam.dist,
            self.ball_level_dn - self.background_dn,
        )
        return out


@numba.njit(cache=True)
def _chessboard_kernel(
    K, dist, R_world_cam, c_world, R_world_board, o_world, cols, rows, square, ss, out
):  # pragma: no cover - compiled
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    k1, k2, p1, p2, k3 = dist[0], dist[1], dist[2], dist[3], dist[4]
    n = R_world_board[:, 2]
    oc = o_world - c_world
    oc_n = oc[0] * n[0] + oc[1] * n[1] + oc[2] * n[2]
    for v in range(out.shape[0]):
        for u in range(out.shape[1]):
            acc = 0.0
            for sy in range(ss):
                for sx in range(ss):
                    pu = u + (sx + 0.5) / ss - 0.5
                    pv = v + (sy + 0.5) / ss - 0.5
                    x, y = undistort_point(
                        (pu - cx) / fx, (pv - cy) / fy, k1, k2, p1, p2, k3, 20, 1e-12
                    )
                    d0 = R_world_cam[0, 0] * x + R_world_cam[0, 1] * y + R_world_cam[0, 2]
                    d1 = R_world_cam[1, 0] * x + R_world_cam[1, 1] * y + R_world_cam[1, 2]
                    d2 = R_world_cam[2, 0] * x + R_world_cam[2, 1] * y + R_world_cam[2, 2]
                    den = d0 * n[0] + d1 * n[1] + d2 * n[2]
                    val = 70.0  # the room behind the board
                    if den != 0.0:
                        s = oc_n / den
                        if s > 0.0:
                            h0, h1, h2 = s * d0 - oc[0], s * d1 - oc[1], s * d2 - oc[2]
                            bu = (
                                h0 * R_world_board[0, 0]
                                + h1 * R_world_board[1, 0]
                                + h2 * R_world_board[2, 0]
                            ) / square
                            bv = (
                                h0 * R_world_board[0, 1]
                                + h1 * R_world_board[1, 1]
                                + h2 * R_world_board[2, 1]
                            ) / square
                            if -2.0 < bu < cols + 1.0 and -2.0 < bv < rows + 1.0:
                                val = 215.0
                                if -1.0 < bu < cols and -1.0 < bv < rows:
                                    if (math.floor(bu) + math.floor(bv)) % 2 == 0:
                                        val = 25.0
                    acc += val
            out[v, u] = acc / (ss * ss)


def render_chessboard(
    camera: PinholeCamera,
    T_world_board: FloatArray,
    pattern: tuple[int, int],
    square_m: float,
    rng: np.random.Generator,
    noise_dn: float = 2.0,
    supersample: int = 4,
) -> ImageU8:
    """A planar chessboard with ``pattern = (cols, rows)`` inner corners, corner (i, j)
    at board point ``(i·square, j·square, 0)``, one square of white margin, seen by
    ``camera``: every sub-pixel ray is traced through the lens model to the board plane."""
    cols, rows = pattern
    values = np.empty((camera.height, camera.width))
    T = np.asarray(T_world_board, dtype=np.float64)
    _chessboard_kernel(
        camera.K,
        camera.dist,
        np.ascontiguousarray(camera.T_world_cam[:3, :3]),
        np.ascontiguousarray(camera.T_world_cam[:3, 3]),
        np.ascontiguousarray(T[:3, :3]),
        np.ascontiguousarray(T[:3, 3]),
        cols,
        rows,
        float(square_m),
        int(supersample),
        values,
    )
    values += rng.normal(0.0, noise_dn, size=values.shape)
    return np.clip(values + 0.5, 0, 255).astype(np.uint8)


def board_extent_points(pattern: tuple[int, int], square_m: float) -> FloatArray:
    """(4, 3) board-frame corners of the printed area (one square of margin)."""
    cols, rows = pattern
    lo, hx, hy = -square_m, cols * square_m, rows * square_m
    return np.array([[lo, lo, 0.0], [hx, lo, 0.0], [hx, hy, 0.0], [lo, hy, 0.0]])


def random_board_poses(
    cameras: tuple[PinholeCamera, ...],
    pattern: tuple[int, int],
    square_m: float,
    count: int,
    rng: np.random.Generator,
    depth_m: tuple[float, float] = (1.2, 2.4),
    max_tilt_deg: float = 40.0,
    margin_px: float = 12.0,
) -> list[FloatArray]:
    """``count`` board poses ``T_world_board`` seen whole by every camera in ``cameras``,
    spread over the first camera's image and tilted up to ``max_tilt_deg`` (a person
    waving a board in front of the rig)."""
    first = cameras[0]
    extent = board_extent_points(pattern, square_m)
    centre_board = extent.mean(axis=0)
    poses: list[FloatArray] = []
    for _ in range(2000 * count):
        if len(poses) == count:
            break
        px = np.array([[rng.uniform(0, first.width), rng.uniform(0, first.height)]])
        c, d = first.rays_world(px)
        centre = c + rng.uniform(*depth_m) * d[0]
        viewers = np.mean([cam.T_world_cam[:3, 3] for cam in cameras], axis=0)
        # board z axis points away from the cameras (OpenCV boards are seen from -z)
        T = look_at(centre, 2 * centre - viewers, rng.uniform(-np.pi, np.pi))
        tilt = np.deg2rad(max_tilt_deg)
        R = T[:3, :3] @ rot_x(rng.uniform(-tilt, tilt)) @ rot_y(rng.uniform(-tilt, tilt))
        T_wb = np.eye(4)
        T_wb[:3, :3] = R
        T_wb[:3, 3] = centre - R @ centre_board
        corners_world = extent @ R.T + T_wb[:3, 3]
        if all(
            np.all(cam.to_cam(corners_world)[:, 2] > 0.3)
            and np.all(cam.in_image(cam.project(corners_world), margin_px))
            for cam in cameras
        ):
            poses.append(T_wb)
    if len(poses) < count:
        raise RuntimeError(f"found only {len(poses)} of {count} board poses seen by all cameras")
    return poses
