"""The Foxglove scene (ball, trail, predicted impact, racket) and the racket's ``/tf``,
derived from the recorded messages on the writer thread.

The messages follow Foxglove's published schemas (``foxglove.SceneUpdate``,
``foxglove.FrameTransform``; see ``channels``): every field those schemas list is filled.
"""

from __future__ import annotations

import collections
import math
from typing import Any

import numpy as np

from core.events import EventKind
from core.frames import abc_to_matrix, matrix_to_quat_wxyz, wxyz_to_xyzw
from core.settings import Settings

from .encoding import stamp

TRAIL_POINTS = 120


def _xyz(p: Any) -> dict[str, float]:
    return {"x": float(p[0]), "y": float(p[1]), "z": float(p[2])}


def _pose(p: Any, q_xyzw: Any = (0.0, 0.0, 0.0, 1.0)) -> dict:
    x, y, z, w = (float(v) for v in q_xyzw)
    return {"position": _xyz(p), "orientation": {"x": x, "y": y, "z": z, "w": w}}


def _rgba(r: float, g: float, b: float, a: float = 1.0) -> dict[str, float]:
    return {"r": r, "g": g, "b": b, "a": a}


_PRIMITIVES = ("arrows", "cubes", "spheres", "cylinders", "lines", "triangles", "texts", "models")


def _entity(entity_id: str, log_ns: int, frame_id: str = "world", **primitives: list) -> dict:
    out: dict[str, Any] = {
        "timestamp": stamp(log_ns),
        "frame_id": frame_id,
        "id": entity_id,
        "lifetime": {"sec": 0, "nsec": 0},
        "frame_locked": frame_id != "world",
        "metadata": [],
    }
    for kind in _PRIMITIVES:
        out[kind] = primitives.get(kind, [])
    return out


def _vector(payload: dict, key: str, n: int) -> np.ndarray:
    v = np.asarray(payload[key], dtype=np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ValueError(f"{key} must be {n} finite numbers")
    return v


class SceneBuilder:
    """Derives the Foxglove scene (ball, trail, predicted impact, racket) and ``/tf``."""

    def __init__(self, rig: Settings) -> None:
        self._ball_d = 2.0 * rig.ball.radius_m
        self._racket_d = 2.0 * rig.robot.racket_radius_m
        self._trail: collections.deque[dict[str, float]] = collections.deque(maxlen=TRAIL_POINTS)
        self._impact: dict | None = None
        self._throw_id: int | None = None

    def _racket(self, log_ns: int) -> dict:
        face = {
            "pose": _pose((0.0, 0.0, -0.003)),
            "size": {"x": self._racket_d, "y": self._racket_d, "z": 0.006},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _rgba(0.8, 0.1, 0.1, 0.9),
        }
        return _entity("racket", log_ns, "racket", cylinders=[face])

    def _impact_entity(self, log_ns: int) -> dict:
        assert self._impact is not None
        p, d = self._impact["p"], self._impact["d"]
        disc = {
            "pose": _pose(p),
            "size": {"x": d, "y": d, "z": 0.002},
            "bottom_scale": 1.0,
            "top_scale": 1.0,
            "color": _rgba(0.1, 0.9, 0.2, 0.6),
        }
        return _entity("impact", log_ns, cylinders=[disc])

    def on_measurement(self, log_ns: int, payload: dict) -> dict:
        p = _vector(payload, "p", 3)
        throw_id = int(payload["throw_id"])
        if throw_id != self._throw_id:
            self._trail.clear()
            self._impact = None
            self._throw_id = throw_id
        self._trail.append(_xyz(p))
        ball = _entity(
            "ball",
            log_ns,
            spheres=[
                {
                    "pose": _pose(p),
                    "size": {"x": self._ball_d, "y": self._ball_d, "z": self._ball_d},
                    "color": _rgba(1.0, 0.55, 0.0),
                }
            ],
        )
        trail = _entity(
            "trail",
            log_ns,
            lines=[
                {
                    "type": 0,
                    "pose": _pose((0.0, 0.0, 0.0)),
                    "thickness": 0.004,
                    "scale_invariant": False,
                    "points": list(self._trail),
                    "color": _rgba(1.0, 0.8, 0.3, 0.8),
                    "colors": [],
                    "indices": [],
                }
            ],
        )
        entities = [ball, trail, self._racket(log_ns)]
        if self._impact is not None:
            entities.append(self._impact_entity(log_ns))
        return {"deletions": [], "entities": entities}

    def on_prediction(self, log_ns: int, payload: dict) -> dict | None:
        if not payload.get("ok"):
            return None
        p = _vector(payload, "position", 3)
        cov = payload.get("cov")
        d = 0.02
        if cov is not None:
            c = _vector(payload, "cov", 49).reshape(7, 7)
            # disc diameter: 2 sigma either side of the larger horizontal std
            d = max(d, 4.0 * math.sqrt(max(c[0, 0], c[1, 1], 0.0)))
        self._impact = {"p": p, "d": min(d, 1.0)}
        return {"deletions": [], "entities": [self._impact_entity(log_ns)]}

    def on_throw(self, log_ns: int, payload: dict) -> dict | None:
        if payload["event"] not in (EventKind.START, EventKind.LOST):
            return None
        self._trail.clear()
        self._impact = None
        ts = stamp(log_ns)
        return {
            "deletions": [
                {"timestamp": ts, "type": 0, "id": i} for i in ("impact", "trail", "ball")
            ],
            "entities": [],
        }

    @staticmethod
    def on_rsi(log_ns: int, payload: dict) -> dict:
        rist = _vector(payload, "rist", 6)
        q = wxyz_to_xyzw(matrix_to_quat_wxyz(abc_to_matrix(rist[3], rist[4], rist[5])))
        return {
            "timestamp": stamp(log_ns),
            "parent_frame_id": "world",
            "child_frame_id": "racket",
            "translation": _xyz(rist[:3]),
            "rotation": {"x": float(q[0]), "y": float(q[1]), "z": float(q[2]), "w": float(q[3])},
        }
