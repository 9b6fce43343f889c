"""SDF primitives (numpy reference, float64, world metres) and the :class:`Shape` base.

Every shape gives ``sdf(points (N,3)) -> (N,)`` (negative inside), ``sdf_grad`` (unit
outward gradient, analytic), ``aabb()`` (``None`` where unbounded) and ``mesh()`` (a
``trimesh.Trimesh`` in the world frame for rendering). Shapes are frozen dataclasses built
without Taichi, so worker processes and scene scripts can make them before ``init``; the
colliders' Taichi evaluation (:mod:`taichi_garment.colliders`) mirrors these formulas in
float32, choosing the same branch on ties.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Final

import numpy as np
import trimesh

from taichi_garment.geometry.marching import marching_tetrahedra
from taichi_garment.geometry.transform import IDENTITY, Transform
from taichi_garment.validation import as_finite_vec3, as_points, as_positive, require

DIRECTION_EPS: Final[float] = 1.0e-12
"""Length (m) below which a direction is undefined (a point on an axis or at a centre);
the Taichi evaluation uses the same value so both fall back to the same direction."""


class Shape:
    """Base of all shapes. Subclasses define ``transform`` and the ``_local_*`` hooks."""

    transform: Transform

    def _local_sdf_grad(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _local_aabb(self) -> tuple[np.ndarray, np.ndarray] | None:
        raise NotImplementedError

    def sdf_and_grad(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) m and unit outward gradient (N, 3) at world points (N, 3)."""
        p = as_points(points)
        d, g = self._local_sdf_grad(self.transform.inverse_apply(p))
        return d, g @ self.transform.R.T

    def sdf(self, points) -> np.ndarray:
        """Signed distance (N,), m, negative inside, at world points (N, 3) m."""
        return self.sdf_and_grad(points)[0]

    def sdf_grad(self, points) -> np.ndarray:
        """Unit outward gradient (N, 3) of :meth:`sdf` at world points (N, 3) m."""
        return self.sdf_and_grad(points)[1]

    def aabb(self) -> tuple[np.ndarray, np.ndarray] | None:
        """World axis-aligned bounds ``(lo (3,), hi (3,))`` in m, ``None`` if unbounded."""
        box = self._local_aabb()
        if box is None:
            return None
        return _transform_aabb(self.transform, box)

    def transformed(self, pose: Transform) -> Shape:
        """The same shape moved rigidly by ``pose`` (world frame): ``pose ∘ transform``."""
        return dataclasses.replace(self, transform=pose.compose(self.transform))

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        """Triangle mesh in the world frame (vertices in m)."""
        return self._marching_mesh(resolution=resolution, **kwargs)

    def _marching_mesh(
        self,
        resolution: int = 48,
        *,
        voxel_size: float | None = None,
        bounds=None,
        project: bool = True,
    ) -> trimesh.Trimesh:
        """Mesh of the zero level set by marching tetrahedra over the AABB.

        Args:
            resolution: cells along the longest AABB side (ignored if voxel_size is given).
            voxel_size: cell size, m.
            bounds: ``(lo (3,), hi (3,))`` world box, m; required for unbounded shapes
                (where it cuts the surface the mesh is open).
            project: move vertices onto the level set by Newton steps along the gradient.
        """
        box = self.aabb() if bounds is None else tuple(np.asarray(b, float) for b in bounds)
        require(box is not None, f"{type(self).__name__} is unbounded: pass bounds=(lo, hi)")
        lo, hi = box
        if voxel_size is None:
            voxel_size = float(np.max(hi - lo)) / max(int(resolution), 2)
        h = as_positive(voxel_size, "voxel_size")
        # Two cells of margin keep the surface off the sampling box so the mesh closes.
        lo = lo - 2 * h
        dims = np.ceil((hi + 2 * h - lo) / h).astype(int) + 1
        axes = [lo[i] + h * np.arange(dims[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        values = self.sdf(pts).reshape(dims)
        verts, faces = marching_tetrahedra(values, lo, h)
        if project and len(verts):
            for _ in range(4):
                d, g = self.sdf_and_grad(verts)
                verts = verts - np.clip(d, -h, h)[:, None] * g
        return trimesh.Trimesh(verts, faces, process=False)


def _transform_aabb(tf: Transform, box) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = (np.asarray(b, dtype=np.float64) for b in box)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    w = tf.apply(corners)
    return w.min(axis=0), w.max(axis=0)


def _sign(x: np.ndarray) -> np.ndarray:
    # Zero counts as positive so numpy and Taichi pick the same side on symmetry planes.
    return np.where(x >= 0, 1.0, -1.0)


def _box_sdf_grad(q: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = len(q)
    s = _sign(q)
    d = np.abs(q) - b
    out = np.maximum(d, 0.0)
    lo = np.linalg.norm(out, axis=1)
    outside = lo > 0
    ax = np.argmax(d, axis=1)
    rows = np.arange(n)
    val = np.where(outside, lo, d[rows, ax])
    g_in = np.zeros_like(q)
    g_in[rows, ax] = s[rows, ax]
    g_out = out / np.where(outside, lo, 1.0)[:, None] * s
    return val, np.where(outside[:, None], g_out, g_in)


def _radial(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distance from the local z axis (N,) and the unit radial direction (N, 2)."""
    rho = np.hypot(q[:, 0], q[:, 1])
    ok = rho > DIRECTION_EPS
    u = np.where(ok[:, None], q[:, :2] / np.where(ok, rho, 1.0)[:, None], [1.0, 0.0])
    return rho, u


def _lift_radial(g2: np.ndarray, u: np.ndarray, sz: np.ndarray | None = None) -> np.ndarray:
    """(radial, axial) gradient (N, 2) -> local 3-D gradient (N, 3)."""
    gz = g2[:, 1] if sz is None else g2[:, 1] * sz
    return np.stack([g2[:, 0] * u[:, 0], g2[:, 0] * u[:, 1], gz], axis=1)


def _hollow_segments(ri: float, ro: float, h: float, t: float) -> np.ndarray:
    """Boundary of the drum's (rho, z) profile as 5 segments (5, 2, 2); the axis is open."""
    v = np.array([[0, -h], [ro, -h], [ro, h], [ri, h], [ri, -h + t], [0, -h + t]], float)
    return np.stack([v[:-1], v[1:]], axis=1)


@dataclasses.dataclass(frozen=True)
class Plane(Shape):
    """Half-space ``dot(normal, p) <= offset`` (local frame) is solid.

    Attributes:
        normal: outward normal (3,), normalised on construction.
        offset: signed distance of the plane from the local origin along normal, m.
    """

    normal: tuple[float, float, float] = (0.0, 0.0, 1.0)
    offset: float = 0.0
    transform: Transform = IDENTITY

    def __post_init__(self):
        n = np.asarray(as_finite_vec3(self.normal, "normal"))
        require(np.linalg.norm(n) > 0, "normal must be non-zero")
        object.__setattr__(self, "normal", as_finite_vec3(n / np.linalg.norm(n), "normal"))
        object.__setattr__(self, "offset", float(self.offset))

    def _local_sdf_grad(self, q):
        n = np.asarray(self.normal)
        return q @ n - self.offset, np.broadcast_to(n, q.shape).copy()

    def _local_aabb(self):
        return None

    def mesh(self, resolution: int = 1, *, size: float = 6.0, center=None) -> trimesh.Trimesh:
        """Square patch of side ``size`` m, ``resolution`` cells per side, centred on the
        projection of ``center`` (world, m; default the local origin) onto the plane."""
        n = np.asarray(self.normal)
        helper = np.array([1.0, 0, 0]) if abs(n[0]) < 0.9 else np.array([0, 1.0, 0])
        u = np.cross(n, helper)
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        c = np.zeros(3) if center is None else self.transform.inverse_apply(center)[0]
        c = c - (c @ n - self.offset) * n
        k = max(int(resolution), 1)
        s = np.linspace(-size / 2, size / 2, k + 1)
        a, b = np.meshgrid(s, s, indexing="ij")
        verts = c + a.reshape(-1, 1) * u + b.reshape(-1, 1) * v
        idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)
        q0, q1, q2, q3 = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
        # (u, v, n) is right-handed, so counter-clockwise in (u, v) faces +n.
        faces = np.concatenate([np.stack([q0, q1, q2], -1).reshape(-1, 3),
                                np.stack([q0, q2, q3], -1).reshape(-1, 3)])
        return trimesh.Trimesh(self.transform.apply(verts), faces, process=False)


@dataclasses.dataclass(frozen=True)
class Box(Shape):
    """Solid box. ``half_extents`` (3,), m, along the local axes."""

    half_extents: tuple[float, float, float] = (0.5, 0.5, 0.5)
    transform: Transform = IDENTITY

    def __post_init__(self):
        he = as_finite_vec3(self.half_extents, "half_extents")
        require(min(he) > 0, "half_extents must be > 0 m")
        object.__setattr__(self, "half_extents", he)

    def _local_sdf_grad(self, q):
        return _box_sdf_grad(q, np.asarray(self.half_extents))

    def _local_aabb(self):
        he = np.asarray(self.half_extents)
        return -he, he

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        m = trimesh.creation.box(extents=2 * np.asarray(self.half_extents))
        m.apply_transform(self.transform.matrix)
        return m


@dataclasses.dataclass(frozen=True)
class RoundedBox(Shape):
    """Box with edges and corners rounded by ``radius``.

    Attributes:
        half_extents: outer half extents (3,), m (the rounding stays inside them).
        radius: edge radius, m, 0 <= radius <= min(half_extents).
    """

    half_extents: tuple[float, float, float] = (0.5, 0.5, 0.5)
    radius: float = 0.05
    transform: Transform = IDENTITY

    def __post_init__(self):
        he = as_finite_vec3(self.half_extents, "half_extents")
        require(min(he) > 0, "half_extents must be > 0 m")
        r = float(self.radius)
        require(0 <= r <= min(he), "radius must be in [0, min(half_extents)] m")
        object.__setattr__(self, "half_extents", he)
        object.__setattr__(self, "radius", r)

    def _local_sdf_grad(self, q):
        d, g = _box_sdf_grad(q, np.asarray(self.half_extents) - self.radius)
        return d - self.radius, g

    def _local_aabb(self):
        he = np.asarray(self.half_extents)
        return -he, he

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        """Subdivided box whose points are pushed radially off the inner core box."""
        he = np.asarray(self.half_extents)
        m = trimesh.creation.box(extents=2 * he)
        for _ in range(max(1, int(round(math.log2(max(resolution, 2) / 2))))):
            m = m.subdivide()
        m.merge_vertices()
        core = he - self.radius
        v = m.vertices
        c = np.clip(v, -core, core)
        off = v - c
        n = off / np.linalg.norm(off, axis=1, keepdims=True)
        out = trimesh.Trimesh(c + self.radius * n, m.faces, process=False)
        out.apply_transform(self.transform.matrix)
        return out


@dataclasses.dataclass(frozen=True)
class Sphere(Shape):
    """Solid ball of ``radius`` m centred at the local origin."""

    radius: float = 0.5
    transform: Transform = IDENTITY

    def __post_init__(self):
        object.__setattr__(self, "radius", as_positive(self.radius, "radius"))

    def _local_sdf_grad(self, q):
        n = np.linalg.norm(q, axis=1)
        ok = n > DIRECTION_EPS
        g = np.where(ok[:, None], q / np.where(ok, n, 1.0)[:, None], [0.0, 0.0, 1.0])
        return n - self.radius, g

    def _local_aabb(self):
        r = np.full(3, self.radius)
        return -r, r

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        # An icosphere of subdivision s has about 5 * 2**s edges around a great circle.
        sub = int(np.clip(round(math.log2(max(resolution, 5) / 5)), 1, 6))
        m = trimesh.creation.icosphere(subdivisions=sub, radius=self.radius)
        m.apply_transform(self.transform.matrix)
        return m


@dataclasses.dataclass(frozen=True)
class Capsule(Shape):
    """Segment ``z in [-half_height, half_height]`` on the local z axis, swept by ``radius``.

    Attributes:
        radius: m.
        half_height: half length of the core segment, m (total length 2*(h + r)).
    """

    radius: float = 0.1
    half_height: float = 0.5
    transform: Transform = IDENTITY

    def __post_init__(self):
        object.__setattr__(self, "radius", as_positive(self.radius, "radius"))
        hh = float(self.half_height)
        require(math.isfinite(hh) and hh >= 0, "half_height must be >= 0 m")
        object.__setattr__(self, "half_height", hh)

    def _local_sdf_grad(self, q):
        v = q.copy()
        v[:, 2] -= np.clip(q[:, 2], -self.half_height, self.half_height)
        n = np.linalg.norm(v, axis=1)
        ok = n > DIRECTION_EPS
        g = np.where(ok[:, None], v / np.where(ok, n, 1.0)[:, None], [1.0, 0.0, 0.0])
        return n - self.radius, g

    def _local_aabb(self):
        r, h = self.radius, self.half_height
        return np.array([-r, -r, -h - r]), np.array([r, r, h + r])

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        r, h = self.radius, self.half_height
        k = max(resolution // 4, 2)
        a = np.linspace(-np.pi / 2, 0, k + 1)
        low = np.stack([r * np.cos(a), -h + r * np.sin(a)], 1)
        high = np.stack([r * np.cos(-a[::-1]), h + r * np.sin(-a[::-1])], 1)
        return _revolve(np.concatenate([low, high]), resolution, self.transform)


@dataclasses.dataclass(frozen=True)
class Cylinder(Shape):
    """Solid cylinder about the local z axis. ``radius`` and ``half_height`` in m."""

    radius: float = 0.5
    half_height: float = 0.5
    transform: Transform = IDENTITY

    def __post_init__(self):
        object.__setattr__(self, "radius", as_positive(self.radius, "radius"))
        object.__setattr__(self, "half_height", as_positive(self.half_height, "half_height"))

    def _local_sdf_grad(self, q):
        rho, u = _radial(q)
        d2 = np.stack([rho - self.radius, np.abs(q[:, 2]) - self.half_height], 1)
        out = np.maximum(d2, 0.0)
        lo = np.linalg.norm(out, axis=1)
        outside = lo > 0
        radial_wins = d2[:, 0] >= d2[:, 1]
        g_in = np.stack([radial_wins, ~radial_wins], 1).astype(float)
        g2 = np.where(outside[:, None], out / np.where(outside, lo, 1.0)[:, None], g_in)
        val = np.where(outside, lo, d2.max(axis=1))
        return val, _lift_radial(g2, u, _sign(q[:, 2]))

    def _local_aabb(self):
        r, h = self.radius, self.half_height
        return np.array([-r, -r, -h]), np.array([r, r, h])

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        r, h = self.radius, self.half_height
        prof = np.array([[0, -h], [r, -h], [r, h], [0, h]], float)
        return _revolve(prof, resolution, self.transform)


@dataclasses.dataclass(frozen=True)
class HollowCylinder(Shape):
    """Drum: cylindrical shell about local z with a closed bottom at -z, open at +z.

    The solid is ``{rho <= outer, |z| <= h} minus {rho < inner, z > -h + bottom_thickness}``;
    the cavity (and everything above the open end) is free space.

    Attributes:
        inner_radius: cavity radius, m.
        outer_radius: outer wall radius, m (> inner_radius).
        half_height: half the drum's total height, m.
        bottom_thickness: thickness of the closed bottom, m (< 2 * half_height).
    """

    inner_radius: float = 0.25
    outer_radius: float = 0.27
    half_height: float = 0.3
    bottom_thickness: float = 0.02
    transform: Transform = IDENTITY

    def __post_init__(self):
        ri = as_positive(self.inner_radius, "inner_radius")
        ro = as_positive(self.outer_radius, "outer_radius")
        h = as_positive(self.half_height, "half_height")
        t = as_positive(self.bottom_thickness, "bottom_thickness")
        require(ri < ro, "inner_radius must be < outer_radius")
        require(t < 2 * h, "bottom_thickness must be < 2 * half_height")
        for name, v in (("inner_radius", ri), ("outer_radius", ro), ("half_height", h),
                        ("bottom_thickness", t)):
            object.__setattr__(self, name, v)

    def _local_sdf_grad(self, q):
        ri, ro, h, t = self.inner_radius, self.outer_radius, self.half_height, self.bottom_thickness
        rho, u = _radial(q)
        x = np.stack([rho, q[:, 2]], 1)
        best = np.full(len(q), np.inf)
        g2 = np.zeros_like(x)
        for a, b in _hollow_segments(ri, ro, h, t):
            ab = b - a
            s = np.clip((x - a) @ ab / (ab @ ab), 0.0, 1.0)
            e = x - (a + s[:, None] * ab)
            d2 = np.sum(e * e, axis=1)
            # Mid-segment the direction is the exact segment normal: (x - c) / |x - c|
            # loses digits near the surface, and float32 kernels must agree with it.
            nrm = np.array([ab[1], -ab[0]]) / np.linalg.norm(ab)
            nrm = np.where(((x - a) @ nrm)[:, None] >= 0, nrm, -nrm)
            dist = np.sqrt(d2)
            ok = dist > DIRECTION_EPS
            to_end = np.where(ok[:, None], e / np.where(ok, dist, 1.0)[:, None], nrm)
            g = np.where(((s > 0) & (s < 1))[:, None], nrm, to_end)
            better = d2 < best
            best = np.where(better, d2, best)
            g2 = np.where(better[:, None], g, g2)
        z = q[:, 2]
        inside = (rho <= ro) & (np.abs(z) <= h) & ~((rho < ri) & (z > -h + t))
        sgn = np.where(inside, -1.0, 1.0)
        return sgn * np.sqrt(best), _lift_radial(g2 * sgn[:, None], u)

    def _local_aabb(self):
        r, h = self.outer_radius, self.half_height
        return np.array([-r, -r, -h]), np.array([r, r, h])

    def mesh(self, resolution: int = 32, **kwargs) -> trimesh.Trimesh:
        seg = _hollow_segments(self.inner_radius, self.outer_radius, self.half_height,
                               self.bottom_thickness)
        prof = np.concatenate([seg[:, 0], seg[-1:, 1]])
        return _revolve(prof, resolution, self.transform)


def _revolve(profile: np.ndarray, sections: int, tf: Transform) -> trimesh.Trimesh:
    """Revolve a (rho, z) polyline (K, 2) that starts and ends on the axis about local z."""
    m = trimesh.creation.revolve(np.asarray(profile, float), sections=max(int(sections), 3))
    if m.volume < 0:
        m.invert()
    m.apply_transform(tf.matrix)
    return m


__all__ = [
    "DIRECTION_EPS",
    "Box",
    "Capsule",
    "Cylinder",
    "HollowCylinder",
    "Plane",
    "RoundedBox",
    "Shape",
    "Sphere",
]
