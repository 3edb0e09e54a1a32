"""The racket set-point passed from the controllers through the safety envelope to the link."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from ..frames import bc_to_normal, normal_to_bc

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class RacketSetpoint:
    """Racket face centre ``position`` (3,) m and orientation ``b``, ``c`` rad (A = 0), in the
    world (= robot base) frame; SPEC Sec. 1 conventions. Immutable (the arrays are read-only).

    ``joints`` (6,) rad (DH sense): the arm's joint solution for this pose that the safety
    envelope checked (limits, step), or None when nobody solved it; the link's joint mode
    sends corrections from it. Equality, hashing and ``as_array`` are the pose's alone."""

    position: FloatArray
    b: float = 0.0
    c: float = 0.0
    joints: FloatArray | None = None

    def __post_init__(self) -> None:
        p = np.array(self.position, dtype=np.float64).reshape(-1)
        if p.shape != (3,):
            raise ValueError(f"RacketSetpoint: position must have shape (3,), got {p.shape}")
        p.flags.writeable = False
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "b", float(self.b))
        object.__setattr__(self, "c", float(self.c))
        if self.joints is not None:
            q = np.array(self.joints, dtype=np.float64).reshape(-1)
            if q.shape != (6,):
                raise ValueError(f"RacketSetpoint: joints must have shape (6,), got {q.shape}")
            q.flags.writeable = False
            object.__setattr__(self, "joints", q)

    def with_joints(self, joints: FloatArray | None) -> RacketSetpoint:
        """The same pose carrying ``joints`` (6,) rad."""
        return RacketSetpoint(self.position, self.b, self.c, joints)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, RacketSetpoint):
            return NotImplemented
        # plain floats: compared every RSI tick, where numpy's call costs ten times more
        return (self.b, self.c) == (other.b, other.c) and (
            self.position.tolist() == other.position.tolist()
        )

    def __hash__(self) -> int:
        return hash((tuple(self.position), self.b, self.c))

    @classmethod
    def from_normal(cls, position: FloatArray, normal: FloatArray) -> RacketSetpoint:
        """Face centre (3,) m and face normal (3,) (any length) → set-point."""
        b, c = normal_to_bc(normal)
        return cls(position, b, c)

    @classmethod
    def from_pose(cls, T_world_racket: FloatArray) -> RacketSetpoint:
        """(4, 4) racket pose → set-point; the rotation about the normal (A) is dropped."""
        T = np.asarray(T_world_racket, dtype=np.float64)
        return cls.from_normal(T[:3, 3], T[:3, 2])

    @classmethod
    def from_array(cls, values: FloatArray) -> RacketSetpoint:
        """(5,) x, y, z m, B, C rad → set-point."""
        v = np.asarray(values, dtype=np.float64)
        return cls(v[:3], float(v[3]), float(v[4]))

    @property
    def normal(self) -> FloatArray:
        """(3,) unit face normal."""
        return bc_to_normal(self.b, self.c)

    @property
    def tilt_rad(self) -> float:
        """Angle between the face normal and world +z."""
        return math.acos(max(-1.0, min(1.0, math.cos(self.b) * math.cos(self.c))))

    def pose(self) -> FloatArray:
        """``T_world_racket`` (4, 4) with A = 0: ``R = Ry(B) Rx(C)``."""
        cb, sb, cc, sc = math.cos(self.b), math.sin(self.b), math.cos(self.c), math.sin(self.c)
        x, y, z = self.position.tolist()
        flat = [
            cb,
            sb * sc,
            sb * cc,
            x,
            0.0,
            cc,
            -sc,
            y,
            -sb,
            cb * sc,
            cb * cc,
            z,
            0.0,
            0.0,
            0.0,
            1.0,
        ]
        return np.array(flat).reshape(4, 4)

    def as_array(self) -> FloatArray:
        """(5,) x, y, z m, B, C rad (the ``SystemState.setpoint`` layout)."""
        return np.array([*self.position, self.b, self.c])

    def is_finite(self) -> bool:
        x, y, z = self.position.tolist()
        return all(map(math.isfinite, (x, y, z, self.b, self.c)))
