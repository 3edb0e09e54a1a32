"""The simulated camera pair: renders the world's ball, batch or live, with faults.

Batch: ``render(t, state)`` is pure rendering of one trigger; ``capture(t, state)`` runs
the same trigger through the per-camera fault path and the pairer (what a live run sees).
Live: ``start()`` runs a trigger thread at ``rate_hz`` that asks ``ball_at(t)`` for the
ball and queues the paired frames for ``read()``.
"""

from __future__ import annotations

import logging
import math
import queue
import threading
import time
from collections.abc import Callable

import numpy as np
import numpy.typing as npt

from core.settings import CameraRigSettings, Settings
from core.vision import StereoRig

from ._frame import CameraImage, CameraPairStats, StereoFrame
from ._pairing import FramePairer
from ._render import CameraRenderer, make_distractors

FloatArray = npt.NDArray[np.float64]
BallAt = Callable[[float], FloatArray | None]
log = logging.getLogger(__name__)

# sub-exposure samples per pixel of smear (enough that the smear looks continuous)
_SAMPLES_PER_PX = 2.0
_MAX_SAMPLES = 24
_GRAVITY = np.array([0.0, 0.0, -9.81])


class SimulatedCameraPair:
    """Two hardware-triggered simulated cameras; see the module docstring.

    ``settings`` is the whole ``Settings`` (for the ball radius) or just the camera rig
    (ball radius 20 mm). Faults: ``inject("desync")`` makes one camera miss the next
    trigger (its counter does not advance); ``drop_probability`` loses frames in transport.
    """

    def __init__(
        self,
        settings: Settings | CameraRigSettings,
        rng: np.random.Generator,
        ball_at: BallAt | None = None,
        clock: Callable[[], float] = time.monotonic,
        rig: StereoRig | None = None,
    ) -> None:
        if isinstance(settings, Settings):
            self.rig_settings = settings.camera_rig
            self.radius_m = settings.ball.radius_m
        else:
            self.rig_settings = settings
            self.radius_m = 0.020
        rs = self.rig_settings
        self.rig = rig if rig is not None else StereoRig.from_settings(rs)
        self.rng = rng
        self.renderers = tuple(
            CameraRenderer(
                cam,
                rng,
                rs.noise_dn,
                rs.background_dn,
                rs.ball_level_dn,
                make_distractors(rng, cam.width, cam.height) if rs.distractors else (),
            )
            for cam in self.rig.cameras
        )
        self.period_s = 1.0 / rs.rate_hz
        self.drop_probability = rs.drop_probability
        self._ball_at = ball_at
        self._clock = clock
        self._pairer = FramePairer(self.period_s)
        self._counters = [0, 0]
        self._skip_next = [False, False]
        self._drop_next = [False, False]
        self._lock = threading.Lock()
        self._queue: queue.Queue[StereoFrame] = queue.Queue(maxsize=8)
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reader_dropped = 0
        self._stalled_until = -math.inf
        self._fps = 0.0
        self._last_pair_t: float | None = None

    # --- rendering -------------------------------------------------------------------

    def exposure_samples(self, ball_state: FloatArray) -> FloatArray:
        """(K, 3) ball centres spread over the exposure, centred on the trigger time.

        Over a few ms the flight is a parabola to well under a µm, so the samples use the
        state's velocity and gravity only.
        """
        s = np.asarray(ball_state, dtype=np.float64)
        exp = self.rig_settings.exposure_s
        cam = self.rig.left
        depth = max(float(cam.to_cam(s[None, :3])[0, 2]), 0.1)
        smear_px = float(np.linalg.norm(s[3:6])) * exp * cam.K[0, 0] / depth
        k = int(min(max(math.ceil(smear_px * _SAMPLES_PER_PX) + 1, 1), _MAX_SAMPLES))
        dt = (np.arange(k) + 0.5) / k * exp - 0.5 * exp
        return s[:3] + dt[:, None] * s[3:6] + 0.5 * (dt**2)[:, None] * _GRAVITY

    def render_images(self, ball_state: FloatArray | None) -> tuple[npt.NDArray, npt.NDArray]:
        samples = None if ball_state is None else self.exposure_samples(ball_state)
        left, right = (r.render(samples, self.radius_m) for r in self.renderers)
        return left, right

    def render(self, t: float, ball_state: FloatArray | None) -> StereoFrame:
        """Pure rendering of the trigger at ``t`` (s) with the ball state (9,) or None;
        the counter is the trigger index ``round(t · rate_hz)``."""
        left, right = self.render_images(ball_state)
        n = int(round(t / self.period_s))
        return StereoFrame(float(t), n, (left, right), (n, n))

    # --- faults and pairing (batch and live) -------------------------------------------

    def inject(self, fault: str, camera: int | None = None) -> None:
        """One-shot fault on one camera (random unless given): ``"desync"`` it misses the
        next trigger (its counter stays); ``"drop"`` its next frame is lost in transport."""
        if fault not in ("desync", "drop"):
            raise ValueError(f"unknown camera fault {fault!r}; known: 'desync', 'drop'")
        cam = int(self.rng.integers(2)) if camera is None else int(camera)
        if cam not in (0, 1):
            raise ValueError(f"camera must be 0 or 1, got {camera}")
        with self._lock:
            (self._skip_next if fault == "desync" else self._drop_next)[cam] = True

    def capture(self, t: float, ball_state: FloatArray | None) -> list[StereoFrame]:
        """One trigger through the faults and the pairer: the frames it completes."""
        images = self.render_images(ball_state)
        out: list[StereoFrame] = []
        # the two cameras' frames arrive in either order
        order = (0, 1) if self.rng.random() < 0.5 else (1, 0)
        with self._lock:
            for cam in order:
                if self._skip_next[cam]:
                    self._skip_next[cam] = False
                    continue  # missed trigger: no frame, counter stays
                self._counters[cam] += 1
                if self._drop_next[cam] or (
                    self.drop_probability > 0.0 and self.rng.random() < self.drop_probability
                ):
                    self._drop_next[cam] = False
                    continue  # lost in transport: the camera counted it
                out += self._pairer.push(
                    CameraImage(cam, self._counters[cam], float(t), images[cam])
                )
        return out

    # --- live ------------------------------------------------------------------------

    def stall(self, seconds: float) -> None:
        """Deliver nothing for ``seconds`` from now (a hung transport; the cameras go on
        counting their triggers, so the frames are dropped)."""
        self._stalled_until = self._clock() + seconds

    def start(self) -> None:
        if self._ball_at is None:
            raise RuntimeError("SimulatedCameraPair.start: live mode needs ball_at(t)")
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sim-cameras", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def read(self, timeout_s: float) -> StereoFrame | None:
        try:
            return self._queue.get(timeout=max(timeout_s, 0.0))
        except queue.Empty:
            return None

    @property
    def stats(self) -> CameraPairStats:
        with self._lock:
            base = self._pairer.stats(self._fps)
        return CameraPairStats(
            base.frames, base.desyncs, base.dropped + self._reader_dropped, base.fps
        )

    def _run(self) -> None:
        assert self._ball_at is not None
        t_next = self._clock()
        while not self._stop.is_set():
            wait = t_next - self._clock()
            if wait > 0.0 and self._stop.wait(wait):
                break
            t = t_next
            t_next += self.period_s
            behind = self._clock() - t_next
            if behind > 0.0:
                # fell behind (a busy machine): the trigger generator kept its grid, so the
                # cameras took the frames this thread overslept and they were lost on the way
                # (their counters advance, as a hardware-triggered camera's do)
                missed = int(behind // self.period_s) + 1
                t_next += missed * self.period_s
                self._missed(missed)
            try:
                frames = self.capture(t, self._ball_at(t))
            except Exception:  # a broken world state must not stop the cameras
                log.exception("simulated cameras: trigger at %.3f s failed", t)
                continue
            if t < self._stalled_until:
                self._reader_dropped += len(frames)
                continue
            for frame in frames:
                self._deliver(frame)

    def _missed(self, n: int) -> None:
        """``n`` triggers whose frames both cameras took and the transport lost."""
        with self._lock:
            self._counters[0] += n
            self._counters[1] += n
        self._reader_dropped += n

    def _deliver(self, frame: StereoFrame) -> None:
        if self._last_pair_t is not None:
            dt = frame.t_trigger - self._last_pair_t
            if dt > 0.0:
                self._fps = 1.0 / dt if self._fps == 0.0 else 0.9 * self._fps + 0.1 / dt
        self._last_pair_t = frame.t_trigger
        try:
            self._queue.put_nowait(frame)
        except queue.Full:
            # the reader is behind: the newest frame matters, the oldest goes
            try:
                self._queue.get_nowait()
                self._reader_dropped += 1
            except queue.Empty:
                pass
            self._queue.put_nowait(frame)
