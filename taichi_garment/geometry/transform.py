"""Rigid transforms local -> world (numpy, float64, metres)."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from taichi_garment.validation import as_finite_vec3, as_points, require


@dataclasses.dataclass(frozen=True)
class Transform:
    """Rigid transform local -> world: ``p_world = rotation @ p_local + position``.

    Attributes:
        position: translation, m, 3 floats.
        rotation: proper rotation matrix (3, 3), stored as nested tuples (row-major).
    """

    position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rotation: tuple[tuple[float, float, float], ...] = (
        (1.0, 0.0, 0.0),
        (0.0, 1.0, 0.0),
        (0.0, 0.0, 1.0),
    )

    def __post_init__(self):
        object.__setattr__(self, "position", as_finite_vec3(self.position, "position"))
        r = np.asarray(self.rotation, dtype=np.float64)
        require(r.shape == (3, 3) and bool(np.all(np.isfinite(r))), "rotation must be 3x3")
        # Tolerance admits float32 round trips and user-typed matrices, not shears.
        require(
            np.allclose(r @ r.T, np.eye(3), atol=1e-5) and np.linalg.det(r) > 0,
            "rotation must be orthonormal with det +1",
        )
        object.__setattr__(self, "rotation", tuple(tuple(float(x) for x in row) for row in r))

    @property
    def R(self) -> np.ndarray:
        """Rotation matrix (3, 3)."""
        return np.array(self.rotation, dtype=np.float64)

    @property
    def t(self) -> np.ndarray:
        """Translation (3,), m."""
        return np.array(self.position, dtype=np.float64)

    @property
    def matrix(self) -> np.ndarray:
        """Homogeneous matrix (4, 4)."""
        m = np.eye(4)
        m[:3, :3] = self.R
        m[:3, 3] = self.t
        return m

    @staticmethod
    def identity() -> Transform:
        return Transform()

    @staticmethod
    def from_translation(x: float, y: float, z: float) -> Transform:
        return Transform(position=(x, y, z))

    @staticmethod
    def from_axis_angle(axis, angle: float, position=(0.0, 0.0, 0.0)) -> Transform:
        """Rotation by ``angle`` (rad, right-handed) about ``axis`` (3,), then translation (m)."""
        a = np.asarray(axis, dtype=np.float64).reshape(3)
        n = np.linalg.norm(a)
        require(n > 0, "axis must be non-zero")
        x, y, z = a / n
        c, s = math.cos(angle), math.sin(angle)
        k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        r = c * np.eye(3) + s * k + (1 - c) * np.outer(a / n, a / n)
        return Transform(position=position, rotation=r)

    @staticmethod
    def from_euler_xyz(rx: float, ry: float, rz: float, position=(0.0, 0.0, 0.0)) -> Transform:
        """Extrinsic x, then y, then z rotations (rad): ``R = Rz @ Ry @ Rx``."""
        rot = (
            Transform.from_axis_angle((0, 0, 1), rz).R
            @ Transform.from_axis_angle((0, 1, 0), ry).R
            @ Transform.from_axis_angle((1, 0, 0), rx).R
        )
        return Transform(position=position, rotation=rot)

    def compose(self, other: Transform) -> Transform:
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Transform(position=self.R @ other.t + self.t, rotation=self.R @ other.R)

    def inverse(self) -> Transform:
        return Transform(position=-(self.R.T @ self.t), rotation=self.R.T)

    def apply(self, points) -> np.ndarray:
        """Local -> world for points (N, 3), m."""
        return as_points(points) @ self.R.T + self.t

    def inverse_apply(self, points) -> np.ndarray:
        """World -> local for points (N, 3), m."""
        return (as_points(points) - self.t) @ self.R

    def apply_vectors(self, vectors) -> np.ndarray:
        """Rotate directions (N, 3) local -> world (no translation)."""
        return as_points(vectors) @ self.R.T


IDENTITY: Transform = Transform()
"""The identity pose, the default ``transform`` of every shape."""

__all__ = ["IDENTITY", "Transform"]
