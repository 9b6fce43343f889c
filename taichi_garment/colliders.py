"""Signed-distance scene colliders: numpy reference shapes and their Taichi evaluation.

Shapes are frozen dataclasses built without Taichi (worker processes and scene scripts
can make them before ``taichi_garment.init``). Every shape gives, in world metres:

* ``sdf(points (N,3)) -> (N,)``: signed distance, negative inside the solid;
* ``sdf_grad(points (N,3)) -> (N,3)``: unit outward gradient (analytic);
* ``aabb() -> (lo (3,), hi (3,))`` or ``None`` where unbounded (planes);
* ``mesh(...) -> trimesh.Trimesh``: a triangle mesh in the world frame for rendering.

:class:`ColliderSet` packs a list of :class:`Collider` into flat numpy arrays and
:meth:`ColliderSet.upload` turns them into ``ti.ndarray`` (not fields: several models must
coexist in one process and fields cannot be allocated after the first kernel launch).
Inside kernels, :func:`eval_collider` runs each collider's postfix CSG program with a
small local stack and returns ``vec4(distance, gradient)``.

Packed layouts (C colliders, P primitives, M ops, G grid values; each at least 1 long so an
empty set still uploads):

* ``ops``    int32 (M, 2): ``[opcode (Op), arg]``; PUSH's arg is a primitive index,
  UNION/INTERSECT's the number of operands popped, SUBTRACT's is 2 (a - b, b on top).
* ``prim_i`` int32 (P, 5): ``[PrimitiveType, grid_offset, nx, ny, nz]`` (grid-only fields 0).
* ``prim_f`` float32 (P, 20): ``[0:9]`` world->local rotation R^T row-major, ``[9:12]``
  the primitive's world position t (local = R^T (p - t)), ``[12:20]`` parameters, see
  :class:`PrimitiveType`.
* ``grid``   float32 (G,): all GridSDF values, C-order (x slowest) per primitive, m.
* ``coll_i`` int32 (C, 2): ``[first op, op count]``.
* ``coll_f`` float32 (C, 8): ``[mu_static, mu_kinetic, aabb_lo xyz, aabb_hi xyz]`` (m;
  +-1e30 where unbounded).

Kernel use (the ndarrays are plain kernel arguments, forwarded to the funcs)::

    @ti.kernel
    def contact(x: ti.types.ndarray(dtype=ti.f32, ndim=2), n_col: ti.i32,
                ops: ti.types.ndarray(dtype=ti.i32, ndim=2),
                prim_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
                prim_f: ti.types.ndarray(dtype=ti.f32, ndim=2),
                grid: ti.types.ndarray(dtype=ti.f32, ndim=1),
                coll_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
                coll_f: ti.types.ndarray(dtype=ti.f32, ndim=2)):
        for i in range(x.shape[0]):
            p = ti.math.vec3(x[i, 0], x[i, 1], x[i, 2])
            for c in range(n_col):
                if aabb_distance(c, p, coll_f) < margin:
                    r = eval_collider(c, p, ops, prim_i, prim_f, grid, coll_i)  # vec4
                    ...

    contact(x, arrays.num_colliders, *arrays.args)
"""

import dataclasses
import enum
import math
from collections.abc import Sequence

import numpy as np
import taichi as ti
import trimesh

from taichi_garment import runtime

MAX_STACK = 8
"""Deepest CSG operand stack a collider program may need (Taichi local array size)."""

PRIM_I_WIDTH = 5
PRIM_F_WIDTH = 20
COLL_F_WIDTH = 8
_PARAM = 12  # first parameter column of prim_f
_BIG = 1.0e30  # "unbounded" distance/aabb in float32 kernels
_EPS = 1.0e-12  # below this a direction is undefined (point on an axis/centre)


class PrimitiveType(enum.IntEnum):
    """Primitive kinds and their parameters in ``prim_f[12:20]`` (local frame, metres)."""

    PLANE = 0  # unit normal xyz, offset
    BOX = 1  # half extents xyz
    ROUNDED_BOX = 2  # outer half extents xyz, edge radius
    SPHERE = 3  # radius
    CAPSULE = 4  # radius, half height of the core segment (axis z)
    CYLINDER = 5  # radius, half height (axis z)
    HOLLOW_CYLINDER = 6  # inner radius, outer radius, half height, bottom thickness
    GRID = 7  # grid origin xyz, voxel size


class Op(enum.IntEnum):
    """Opcodes of a collider's postfix CSG program."""

    PUSH = 0
    UNION = 1
    INTERSECT = 2
    SUBTRACT = 3


# Plain ints: Taichi folds module-level Python ints into kernel constants.
_T_PLANE = int(PrimitiveType.PLANE)
_T_BOX = int(PrimitiveType.BOX)
_T_ROUNDED_BOX = int(PrimitiveType.ROUNDED_BOX)
_T_SPHERE = int(PrimitiveType.SPHERE)
_T_CAPSULE = int(PrimitiveType.CAPSULE)
_T_CYLINDER = int(PrimitiveType.CYLINDER)
_T_HOLLOW = int(PrimitiveType.HOLLOW_CYLINDER)
_T_GRID = int(PrimitiveType.GRID)
_OP_PUSH = int(Op.PUSH)
_OP_UNION = int(Op.UNION)
_OP_INTERSECT = int(Op.INTERSECT)
_OP_SUBTRACT = int(Op.SUBTRACT)


def _require(cond: bool, msg: str) -> None:
    if not cond:
        raise ValueError(msg)


def _vec3(value, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    ok = arr.shape == (3,) and bool(np.all(np.isfinite(arr)))
    _require(ok, f"{name} must be 3 finite floats")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


def _positive(value, name: str) -> float:
    v = float(value)
    _require(math.isfinite(v) and v > 0, f"{name} must be a finite float > 0 m")
    return v


def _points(points) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim == 1:
        p = p.reshape(1, 3)
    _require(p.ndim == 2 and p.shape[1] == 3, f"points must have shape (N, 3), got {p.shape}")
    return p


# --------------------------------------------------------------------------------------
# Rigid transforms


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
        object.__setattr__(self, "position", _vec3(self.position, "position"))
        r = np.asarray(self.rotation, dtype=np.float64)
        _require(r.shape == (3, 3) and bool(np.all(np.isfinite(r))), "rotation must be 3x3")
        # Tolerance admits float32 round trips and user-typed matrices, not shears.
        _require(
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
    def identity() -> "Transform":
        return Transform()

    @staticmethod
    def from_translation(x: float, y: float, z: float) -> "Transform":
        return Transform(position=(x, y, z))

    @staticmethod
    def from_axis_angle(axis, angle: float, position=(0.0, 0.0, 0.0)) -> "Transform":
        """Rotation by ``angle`` (rad, right-handed) about ``axis`` (3,), then translation (m)."""
        a = np.asarray(axis, dtype=np.float64).reshape(3)
        n = np.linalg.norm(a)
        _require(n > 0, "axis must be non-zero")
        x, y, z = a / n
        c, s = math.cos(angle), math.sin(angle)
        k = np.array([[0, -z, y], [z, 0, -x], [-y, x, 0]])
        r = c * np.eye(3) + s * k + (1 - c) * np.outer(a / n, a / n)
        return Transform(position=position, rotation=r)

    @staticmethod
    def from_euler_xyz(rx: float, ry: float, rz: float, position=(0.0, 0.0, 0.0)) -> "Transform":
        """Extrinsic x, then y, then z rotations (rad): ``R = Rz @ Ry @ Rx``."""
        rot = (
            Transform.from_axis_angle((0, 0, 1), rz).R
            @ Transform.from_axis_angle((0, 1, 0), ry).R
            @ Transform.from_axis_angle((1, 0, 0), rx).R
        )
        return Transform(position=position, rotation=rot)

    def compose(self, other: "Transform") -> "Transform":
        """``self ∘ other``: apply ``other`` first, then ``self``."""
        return Transform(position=self.R @ other.t + self.t, rotation=self.R @ other.R)

    def inverse(self) -> "Transform":
        return Transform(position=-(self.R.T @ self.t), rotation=self.R.T)

    def apply(self, points) -> np.ndarray:
        """Local -> world for points (N, 3), m."""
        return _points(points) @ self.R.T + self.t

    def inverse_apply(self, points) -> np.ndarray:
        """World -> local for points (N, 3), m."""
        return (_points(points) - self.t) @ self.R

    def apply_vectors(self, vectors) -> np.ndarray:
        """Rotate directions (N, 3) local -> world (no translation)."""
        return _points(vectors) @ self.R.T


_IDENTITY = Transform()


# --------------------------------------------------------------------------------------
# Shapes: numpy reference


class Shape:
    """Base of all shapes. Subclasses define ``transform`` and the ``_local_*`` hooks."""

    transform: Transform

    def _local_sdf_grad(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def _local_aabb(self) -> tuple[np.ndarray, np.ndarray] | None:
        raise NotImplementedError

    def sdf_and_grad(self, points) -> tuple[np.ndarray, np.ndarray]:
        """Signed distance (N,) m and unit outward gradient (N, 3) at world points (N, 3)."""
        p = _points(points)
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

    def transformed(self, pose: "Transform") -> "Shape":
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
        _require(box is not None, f"{type(self).__name__} is unbounded: pass bounds=(lo, hi)")
        lo, hi = box
        if voxel_size is None:
            voxel_size = float(np.max(hi - lo)) / max(int(resolution), 2)
        h = _positive(voxel_size, "voxel_size")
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
    ok = rho > _EPS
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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        n = np.asarray(_vec3(self.normal, "normal"))
        _require(np.linalg.norm(n) > 0, "normal must be non-zero")
        object.__setattr__(self, "normal", _vec3(n / np.linalg.norm(n), "normal"))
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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        he = _vec3(self.half_extents, "half_extents")
        _require(min(he) > 0, "half_extents must be > 0 m")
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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        he = _vec3(self.half_extents, "half_extents")
        _require(min(he) > 0, "half_extents must be > 0 m")
        r = float(self.radius)
        _require(0 <= r <= min(he), "radius must be in [0, min(half_extents)] m")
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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))

    def _local_sdf_grad(self, q):
        n = np.linalg.norm(q, axis=1)
        ok = n > _EPS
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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        hh = float(self.half_height)
        _require(math.isfinite(hh) and hh >= 0, "half_height must be >= 0 m")
        object.__setattr__(self, "half_height", hh)

    def _local_sdf_grad(self, q):
        v = q.copy()
        v[:, 2] -= np.clip(q[:, 2], -self.half_height, self.half_height)
        n = np.linalg.norm(v, axis=1)
        ok = n > _EPS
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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        object.__setattr__(self, "radius", _positive(self.radius, "radius"))
        object.__setattr__(self, "half_height", _positive(self.half_height, "half_height"))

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
    transform: Transform = _IDENTITY

    def __post_init__(self):
        ri = _positive(self.inner_radius, "inner_radius")
        ro = _positive(self.outer_radius, "outer_radius")
        h = _positive(self.half_height, "half_height")
        t = _positive(self.bottom_thickness, "bottom_thickness")
        _require(ri < ro, "inner_radius must be < outer_radius")
        _require(t < 2 * h, "bottom_thickness must be < 2 * half_height")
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
            ok = dist > _EPS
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


# --------------------------------------------------------------------------------------
# Voxel-grid SDF


@dataclasses.dataclass(frozen=True, eq=False)
class GridSDF(Shape):
    """Signed distances sampled on a regular grid, trilinearly interpolated.

    Node ``(i, j, k)`` sits at local ``origin + voxel_size * (i, j, k)``. Outside the grid
    box the value is the distance to the box plus the value at the clamped point.

    Attributes:
        values: (nx, ny, nz) signed distances, m, each n >= 2 (stored read-only float64).
        origin: local position of node (0, 0, 0), m.
        voxel_size: node spacing, m.
    """

    values: np.ndarray
    origin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    voxel_size: float = 0.01
    transform: Transform = _IDENTITY

    def __post_init__(self):
        v = np.array(self.values, dtype=np.float64)
        _require(v.ndim == 3 and min(v.shape) >= 2, "values must be (nx, ny, nz), each >= 2")
        _require(bool(np.all(np.isfinite(v))), "values must be finite")
        v.setflags(write=False)
        object.__setattr__(self, "values", v)
        object.__setattr__(self, "origin", _vec3(self.origin, "origin"))
        object.__setattr__(self, "voxel_size", _positive(self.voxel_size, "voxel_size"))

    @property
    def dims(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.values.shape)

    @staticmethod
    def from_mesh(
        mesh: trimesh.Trimesh,
        voxel_size: float,
        padding: float | None = None,
        transform: Transform = _IDENTITY,
        chunk_pairs: int = 1_000_000,
    ) -> "GridSDF":
        """Sample the signed distance of a watertight mesh (vertices in local m).

        Distance is exact point-triangle distance; the sign is the parity of crossings
        of a +z ray per grid column (orientation-independent).

        Args:
            mesh: watertight triangle mesh.
            voxel_size: node spacing, m.
            padding: margin around the mesh bounds, m (default 2 voxels).
            transform: local -> world pose of the result.
            chunk_pairs: points x faces per numpy batch (memory ~ 100 B per pair).
        """
        h = _positive(voxel_size, "voxel_size")
        if not mesh.is_watertight:
            raise ValueError(
                f"GridSDF.from_mesh needs a watertight mesh; this one ({len(mesh.faces)} faces)"
                " has open or non-manifold edges (try trimesh repair.fill_holes)"
            )
        pad = 2 * h if padding is None else float(padding)
        _require(pad >= 0, "padding must be >= 0 m")
        lo = mesh.bounds[0] - pad
        dims = np.ceil((mesh.bounds[1] + pad - lo) / h).astype(int) + 1
        dims = np.maximum(dims, 2)
        axes = [lo[i] + h * np.arange(dims[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        md = _MeshDistance(mesh)
        p_all = pts - md.centre
        d = np.empty(len(pts))
        step = max(1, int(chunk_pairs) // max(md.num_faces, 1))
        for s0 in range(0, len(p_all), step):
            d[s0 : s0 + step] = md.unsigned(p_all[s0 : s0 + step])
        inside = _grid_inside_by_rays(md, axes, h).reshape(-1)
        return GridSDF(np.where(inside, -d, d).reshape(dims), tuple(lo), h, transform)

    @staticmethod
    def from_shape(shape: Shape, voxel_size: float, padding: float | None = None) -> "GridSDF":
        """Bake a bounded shape's world-frame SDF into a grid (identity transform)."""
        box = shape.aabb()
        _require(box is not None, "from_shape needs a bounded shape")
        h = _positive(voxel_size, "voxel_size")
        pad = 2 * h if padding is None else float(padding)
        lo = box[0] - pad
        dims = np.maximum(np.ceil((box[1] + pad - lo) / h).astype(int) + 1, 2)
        axes = [lo[i] + h * np.arange(dims[i]) for i in range(3)]
        pts = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        return GridSDF(shape.sdf(pts).reshape(dims), tuple(lo), h)

    def _local_sdf_grad(self, q):
        v = self.values
        n = np.asarray(v.shape)
        h = self.voxel_size
        u = (q - np.asarray(self.origin)) / h
        uc = np.clip(u, 0.0, n - 1)
        i0 = np.minimum(np.floor(uc).astype(int), n - 2)
        f = uc - i0
        ix, iy, iz = i0.T
        fx, fy, fz = f.T
        c = {(a, b, e): v[ix + a, iy + b, iz + e] for a in (0, 1) for b in (0, 1) for e in (0, 1)}
        c00 = c[0, 0, 0] * (1 - fx) + c[1, 0, 0] * fx
        c01 = c[0, 0, 1] * (1 - fx) + c[1, 0, 1] * fx
        c10 = c[0, 1, 0] * (1 - fx) + c[1, 1, 0] * fx
        c11 = c[0, 1, 1] * (1 - fx) + c[1, 1, 1] * fx
        c0 = c00 * (1 - fy) + c10 * fy
        c1 = c01 * (1 - fy) + c11 * fy
        val = c0 * (1 - fz) + c1 * fz
        e00 = c[1, 0, 0] - c[0, 0, 0]
        e01 = c[1, 0, 1] - c[0, 0, 1]
        e10 = c[1, 1, 0] - c[0, 1, 0]
        e11 = c[1, 1, 1] - c[0, 1, 1]
        gx = (e00 * (1 - fy) + e10 * fy) * (1 - fz) + (e01 * (1 - fy) + e11 * fy) * fz
        gy = (c10 - c00) * (1 - fz) + (c11 - c01) * fz
        gz = c1 - c0
        g = np.stack([gx, gy, gz], 1) / h
        inside_axis = (u >= 0) & (u <= n - 1)
        e = (u - uc) * h
        de = np.linalg.norm(e, axis=1)
        g = g * inside_axis + e / np.where(de > 0, de, 1.0)[:, None]
        gn = np.linalg.norm(g, axis=1)
        ok = gn > _EPS
        g = np.where(ok[:, None], g / np.where(ok, gn, 1.0)[:, None], [0.0, 0.0, 1.0])
        return val + de, g

    def _local_aabb(self):
        o = np.asarray(self.origin)
        return o, o + self.voxel_size * (np.asarray(self.values.shape) - 1)

    def mesh(self, resolution: int | None = None, *, voxel_size: float | None = None,
             project: bool = True, **kwargs) -> trimesh.Trimesh:
        """Marching tetrahedra on the grid's own nodes unless resolution/voxel_size is given."""
        if resolution is not None or voxel_size is not None:
            return self._marching_mesh(resolution or 48, voxel_size=voxel_size,
                                       project=project, **kwargs)
        verts, faces = marching_tetrahedra(self.values, np.asarray(self.origin), self.voxel_size)
        verts = self.transform.apply(verts) if len(verts) else verts
        if project and len(verts):
            for _ in range(4):
                d, g = self.sdf_and_grad(verts)
                verts = verts - np.clip(d, -self.voxel_size, self.voxel_size)[:, None] * g
        return trimesh.Trimesh(verts, faces, process=False)


class _MeshDistance:
    """Per-mesh tables for batched exact point-triangle distances.

    The closest point of a mesh is either inside a face (where the point's projection falls
    inside the triangle) or on an edge, so the distance is the minimum of face-plane
    distances (masked by the inside test) and unique-edge distances. Every pairwise term
    is affine or quadratic in the point, hence one matrix product per chunk; constants are
    folded in as a fourth coordinate, which BLAS also runs faster than 3-wide products.
    """

    def __init__(self, mesh: trimesh.Trimesh):
        # Centring shrinks coordinates so the expanded |p - a|^2 loses no precision.
        self.centre = np.asarray(mesh.bounds, float).mean(axis=0)
        v = np.asarray(mesh.vertices, float) - self.centre
        f = np.asarray(mesh.faces, int)
        a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
        n = np.cross(b - a, c - a)
        nn = np.linalg.norm(n, axis=1)
        good = nn > 1e-20
        nu = n / np.where(good, nn, 1.0)[:, None]
        cols = [np.c_[nu, -np.sum(nu * a, axis=1)]]  # signed plane distance
        # Edge functions (n x (q - p)) . (x - p) >= 0 on all three edges <=> inside;
        # degenerate faces get an always-negative function.
        for e0, e1 in ((a, b), (b, c), (c, a)):
            d = np.cross(n, e1 - e0)
            cols.append(np.c_[d, np.where(good, -np.sum(d * e0, axis=1), -1.0)])
        self.face_w = np.concatenate([m.T for m in cols], axis=1)  # (4, 4F)
        self.num_faces = len(f)
        edges = np.asarray(mesh.edges_unique, int)
        ea, eb = v[edges[:, 0]], v[edges[:, 1]]
        eab = eb - ea
        self.eab2 = np.maximum(np.sum(eab * eab, axis=1), 1e-30)
        self.inv_eab2 = 1.0 / self.eab2
        # Columns: (p - a) . ab and |a|^2 - 2 p . a (add |p|^2 per point).
        self.edge_w = np.concatenate([np.c_[eab, -np.sum(ea * eab, axis=1)].T,
                                      np.c_[-2.0 * ea, np.sum(ea * ea, axis=1)].T], axis=1)
        self.num_edges = len(edges)
        self.v, self.f, self.a, self.b, self.c = v, f, a, b, c

    def unsigned(self, p: np.ndarray) -> np.ndarray:
        """Distance (n,) m from centred points p (n, 3) to the surface."""
        p4 = np.c_[p, np.ones(len(p))]
        p2 = np.sum(p * p, axis=1)
        ne = self.num_edges
        ew = p4 @ self.edge_w
        pa_ab, pa2 = ew[:, :ne], ew[:, ne:]
        pa2 += p2[:, None]
        t = np.clip(pa_ab * self.inv_eab2, 0.0, 1.0)
        pa_ab *= 2.0
        pa_ab -= t * self.eab2
        pa2 -= t * pa_ab
        d2 = pa2.min(axis=1)
        nf = self.num_faces
        fw = p4 @ self.face_w
        inside = (fw[:, nf : 2 * nf] >= 0) & (fw[:, 2 * nf : 3 * nf] >= 0) & (fw[:, 3 * nf :] >= 0)
        plane2 = np.where(inside, np.square(fw[:, :nf]), np.inf).min(axis=1)
        return np.sqrt(np.maximum(np.minimum(d2, plane2), 0.0))

    def winding(self, p: np.ndarray) -> np.ndarray:
        """Generalised winding number (n,) at centred points p (n, 3) (solid angles / 4 pi)."""
        a, b, c = self.a - p[:, None], self.b - p[:, None], self.c - p[:, None]
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("nfi,nfi->nf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nfi,nfi->nf", a, b) * lc
               + np.einsum("nfi,nfi->nf", a, c) * lb + np.einsum("nfi,nfi->nf", b, c) * la)
        return np.arctan2(num, den).sum(axis=1) / (2.0 * np.pi)


def mesh_signed_distance(mesh: trimesh.Trimesh, points, chunk_pairs: int = 1_000_000):
    """Signed distance (N,), m, from points (N, 3) to a closed mesh; negative inside.

    Exact point-triangle distance; the sign is the generalised winding number
    (|w| > 0.5 inside), so inward-facing meshes work too. ``chunk_pairs`` bounds the
    points x faces evaluated per batch (memory ~ 100 B per pair).
    """
    md = _MeshDistance(mesh)
    p_all = _points(points) - md.centre
    out = np.empty(len(p_all))
    step = max(1, int(chunk_pairs) // max(md.num_faces, 1))
    for s0 in range(0, len(p_all), step):
        p = p_all[s0 : s0 + step]
        d = md.unsigned(p)
        out[s0 : s0 + step] = np.where(np.abs(md.winding(p)) > 0.5, -d, d)
    return out


def _grid_inside_by_rays(md: _MeshDistance, axes, h: float) -> np.ndarray:
    """Inside mask (nx, ny, nz) of grid nodes by parity of +z ray crossings per column.

    Rays are shifted by ~1e-4 voxel (incommensurate in x and y) so they miss mesh edges
    and vertices that lie exactly on grid lines; only nodes within that shift of a wall
    can get the wrong sign, an error of < 1e-3 voxel in the distance.
    """
    xs, ys, zs = (ax - c for ax, c in zip(axes, md.centre))
    cx, cy = np.meshgrid(xs + 1.2345e-4 * h, ys + 0.8765e-4 * h, indexing="ij")
    cx, cy = cx.reshape(-1), cy.reshape(-1)
    a, b, c = md.a, md.b, md.c
    nrm = np.cross(b - a, c - a)
    hit_faces = np.nonzero(np.abs(nrm[:, 2]) > 1e-20)[0]  # vertical faces never cross
    delta = np.zeros((len(cx), len(zs) + 1), np.int32)
    step = max(1, 1_000_000 // max(len(hit_faces), 1))
    fa, fb, fc, fn = a[hit_faces], b[hit_faces], c[hit_faces], nrm[hit_faces]

    def edge(p0, p1, x, y):  # 2-D cross product sign of (p1 - p0) x (q - p0)
        return (p1[:, 0] - p0[:, 0]) * (y - p0[:, 1]) - (p1[:, 1] - p0[:, 1]) * (x - p0[:, 0])

    for s0 in range(0, len(cx), step):
        x = cx[s0 : s0 + step, None]
        y = cy[s0 : s0 + step, None]
        w0, w1, w2 = edge(fa, fb, x, y), edge(fb, fc, x, y), edge(fc, fa, x, y)
        hit = ((w0 >= 0) & (w1 >= 0) & (w2 >= 0)) | ((w0 <= 0) & (w1 <= 0) & (w2 <= 0))
        col, face = np.nonzero(hit)
        px, py = x[col, 0], y[col, 0]
        z_hit = fa[face, 2] - (fn[face, 0] * (px - fa[face, 0])
                               + fn[face, 1] * (py - fa[face, 1])) / fn[face, 2]
        # Nodes below a crossing gain one: +1 at column start, -1 from the first node above.
        np.add.at(delta, (col + s0, np.zeros_like(col)), 1)
        np.add.at(delta, (col + s0, np.searchsorted(zs, z_hit, side="left")), -1)
    crossings = np.cumsum(delta[:, :-1], axis=1)
    return (crossings % 2 == 1).reshape(len(xs), len(ys), len(zs))


# --------------------------------------------------------------------------------------
# CSG


class _CSG(Shape):
    def _child_results(self, q):
        return [ch.sdf_and_grad(q) for ch in self.children]

    def transformed(self, pose: "Transform") -> "Shape":
        return type(self)(*self.children, transform=pose.compose(self.transform))


@dataclasses.dataclass(frozen=True, init=False)
class Union(_CSG):
    """Union of ``children`` (sdf = min); ``transform`` moves them all."""

    children: tuple[Shape, ...]
    transform: Transform = _IDENTITY

    def __init__(self, *shapes: Shape, transform: Transform = _IDENTITY):
        _init_nary(self, "Union", shapes, transform)

    def _local_sdf_grad(self, q):
        return _select(self._child_results(q), np.argmin)

    def _local_aabb(self):
        boxes = [c.aabb() for c in self.children]
        if any(b is None for b in boxes):
            return None
        return np.min([b[0] for b in boxes], 0), np.max([b[1] for b in boxes], 0)


@dataclasses.dataclass(frozen=True, init=False)
class Intersection(_CSG):
    """Intersection of ``children`` (sdf = max); ``transform`` moves them all."""

    children: tuple[Shape, ...]
    transform: Transform = _IDENTITY

    def __init__(self, *shapes: Shape, transform: Transform = _IDENTITY):
        _init_nary(self, "Intersection", shapes, transform)

    def _local_sdf_grad(self, q):
        return _select(self._child_results(q), np.argmax)

    def _local_aabb(self):
        boxes = [b for b in (c.aabb() for c in self.children) if b is not None]
        if not boxes:
            return None
        lo = np.max([b[0] for b in boxes], 0)
        return lo, np.maximum(np.min([b[1] for b in boxes], 0), lo)


@dataclasses.dataclass(frozen=True)
class Subtraction(_CSG):
    """``a`` minus ``b`` (sdf = max(a, -b)); ``transform`` moves both."""

    a: Shape
    b: Shape
    transform: Transform = _IDENTITY

    def __post_init__(self):
        _require(isinstance(self.a, Shape) and isinstance(self.b, Shape),
                 "Subtraction operands must be Shapes")
        _require(isinstance(self.transform, Transform), "transform must be a Transform")

    @property
    def children(self) -> tuple[Shape, Shape]:
        return (self.a, self.b)

    def _local_sdf_grad(self, q):
        (da, ga), (db, gb) = self._child_results(q)
        take_b = -db > da
        return np.where(take_b, -db, da), np.where(take_b[:, None], -gb, ga)

    def _local_aabb(self):
        return self.a.aabb()


def _init_nary(obj, name: str, shapes, transform) -> None:
    _require(len(shapes) >= 1, f"{name} needs at least one shape")
    _require(all(isinstance(s, Shape) for s in shapes), f"{name} operands must be Shapes")
    _require(isinstance(transform, Transform), "transform must be a Transform")
    object.__setattr__(obj, "children", tuple(shapes))
    object.__setattr__(obj, "transform", transform)


def _select(results, pick) -> tuple[np.ndarray, np.ndarray]:
    d = np.stack([r[0] for r in results])  # (K, N)
    g = np.stack([r[1] for r in results])  # (K, N, 3)
    k = pick(d, axis=0)  # first extreme wins ties, as in the kernel
    cols = np.arange(d.shape[1])
    return d[k, cols], g[k, cols]


def union(*shapes: Shape, transform: Transform = _IDENTITY) -> Union:
    return Union(*shapes, transform=transform)


def intersection(*shapes: Shape, transform: Transform = _IDENTITY) -> Intersection:
    return Intersection(*shapes, transform=transform)


def subtract(a: Shape, b: Shape, transform: Transform = _IDENTITY) -> Subtraction:
    return Subtraction(a, b, transform)


# --------------------------------------------------------------------------------------
# Marching tetrahedra

# Kuhn split of the unit cube along its 0-7 diagonal; identical in every cube, so face
# diagonals agree between neighbours and the output mesh is closed.
_CUBE = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
_TETS = np.array([[0, 4, 6, 7], [0, 4, 5, 7], [0, 2, 6, 7], [0, 2, 3, 7], [0, 1, 5, 7],
                  [0, 1, 3, 7]])


def _tet_cases() -> list[list[tuple[tuple[int, int], ...]]]:
    """For each inside-bitmask of a tet, triangles as triples of (inside, outside) edges."""
    cases = []
    for mask in range(16):
        ins = [i for i in range(4) if mask >> i & 1]
        out = [i for i in range(4) if not mask >> i & 1]
        if len(ins) in (0, 4):
            cases.append([])
        elif len(ins) == 1:
            cases.append([tuple((ins[0], o) for o in out)])
        elif len(ins) == 3:
            cases.append([tuple((i, out[0]) for i in ins)])
        else:
            (i0, i1), (o0, o1) = ins, out
            quad = [(i0, o0), (i0, o1), (i1, o1), (i1, o0)]
            cases.append([(quad[0], quad[1], quad[2]), (quad[0], quad[2], quad[3])])
    return cases


_CASES = _tet_cases()


def marching_tetrahedra(values: np.ndarray, origin, h: float):
    """Zero level set of a sampled field as a closed triangle mesh, outward oriented.

    Args:
        values: (nx, ny, nz) samples (negative inside) at ``origin + h * (i, j, k)``.
        origin: (3,) position of sample (0, 0, 0), m.
        h: sample spacing, m.

    Returns:
        vertices (V, 3) m and faces (F, 3) int64 (outward normals, counter-clockwise).
    """
    vals = np.asarray(values, dtype=np.float64)
    # Exact zeros would put vertices on nodes and make degenerate, non-manifold corners.
    vals = np.where(vals == 0.0, 1e-9 * h, vals)
    nx, ny, nz = vals.shape
    flat = vals.reshape(-1)
    base = np.stack(np.meshgrid(np.arange(nx - 1), np.arange(ny - 1), np.arange(nz - 1),
                                indexing="ij"), -1).reshape(-1, 3)
    corner_ids = []
    for off in _CUBE:
        c = base + off
        corner_ids.append((c[:, 0] * ny + c[:, 1]) * nz + c[:, 2])
    corner_ids = np.stack(corner_ids, 1)  # (cubes, 8)
    tet_ids = corner_ids[:, _TETS].reshape(-1, 4)  # (tets, 4) global node ids
    s = flat[tet_ids]
    mask = ((s < 0) * (1 << np.arange(4))).sum(axis=1)
    edge_keys, tri_tets = [], []
    for case, tris in enumerate(_CASES):
        if not tris:
            continue
        sel = np.nonzero(mask == case)[0]
        if not len(sel):
            continue
        for tri in tris:
            keys = []
            for i, o in tri:
                keys.append(np.stack([tet_ids[sel, i], tet_ids[sel, o]], 1))
            edge_keys.append(np.stack(keys, 1))  # (k, 3, 2)
            tri_tets.append(sel)
    if not edge_keys:
        return np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64)
    ek = np.concatenate(edge_keys)  # (F, 3, 2): (inside node, outside node)
    tets = np.concatenate(tri_tets)
    lo_id, hi_id = ek.min(axis=2), ek.max(axis=2)
    key = lo_id.astype(np.int64) * flat.size + hi_id
    uniq, inv = np.unique(key.reshape(-1), return_inverse=True)
    e0, e1 = uniq // flat.size, uniq % flat.size
    s0, s1 = flat[e0], flat[e1]
    w = s0 / (s0 - s1)

    def node_pos(ids):
        i = ids // (ny * nz)
        j = (ids // nz) % ny
        k = ids % nz
        return np.asarray(origin, float) + h * np.stack([i, j, k], 1)

    verts = node_pos(e0) + w[:, None] * (node_pos(e1) - node_pos(e0))
    faces = inv.reshape(-1, 3).astype(np.int64)
    # Orient by the triangle through the edge midpoints: it has the same orientation as
    # the interpolated one (each vertex only slides along its edge) but is never
    # degenerate, unlike slivers where a sample is ~0. Outward = along the field's ascent.
    mid = 0.5 * (node_pos(e0) + node_pos(e1))[faces]
    normal = np.cross(mid[:, 1] - mid[:, 0], mid[:, 2] - mid[:, 0])
    tet_pos = node_pos(tet_ids[tets].reshape(-1)).reshape(-1, 4, 3)
    tet_in = (s[tets] < 0)[:, :, None]
    n_in = np.maximum(tet_in.sum(1), 1)
    n_out = np.maximum((~tet_in).sum(1), 1)
    ascent = (tet_pos * ~tet_in).sum(1) / n_out - (tet_pos * tet_in).sum(1) / n_in
    flip = np.sum(normal * ascent, axis=1) < 0
    faces[flip] = faces[flip][:, ::-1]
    return verts, faces


# --------------------------------------------------------------------------------------
# Colliders and packing


@dataclasses.dataclass(frozen=True)
class Collider:
    """A static scene shape with Coulomb friction.

    Attributes:
        shape: any :class:`Shape` (world frame).
        friction: kinetic friction coefficient, dimensionless, >= 0.
        static_friction: static coefficient >= friction; None means 1.25 x friction.
        name: label for logs and USD prims.
    """

    shape: Shape
    friction: float = 0.5
    static_friction: float | None = None
    name: str = ""

    def __post_init__(self):
        _require(isinstance(self.shape, Shape), "shape must be a Shape")
        mu = float(self.friction)
        _require(math.isfinite(mu) and mu >= 0, "friction must be a finite float >= 0")
        object.__setattr__(self, "friction", mu)
        if self.static_friction is not None:
            ms = float(self.static_friction)
            _require(math.isfinite(ms) and ms >= mu, "static_friction must be >= friction")
            object.__setattr__(self, "static_friction", ms)
        _require(isinstance(self.name, str), "name must be a str")

    @property
    def mu_kinetic(self) -> float:
        return self.friction

    @property
    def mu_static(self) -> float:
        return 1.25 * self.friction if self.static_friction is None else self.static_friction

    def transformed(self, pose: "Transform") -> "Collider":
        """Same collider moved by ``pose``; packs to arrays of identical shapes."""
        return dataclasses.replace(self, shape=self.shape.transformed(pose))


def _flatten(shape: Shape, parent: Transform, prims: list, ops: list) -> None:
    world = parent.compose(shape.transform)
    if isinstance(shape, (Union, Intersection)):
        # Emitted as a left fold of binary ops: the stack then stays 2 deep however many
        # children there are, and the first child still wins ties.
        op = Op.UNION if isinstance(shape, Union) else Op.INTERSECT
        for i, ch in enumerate(shape.children):
            _flatten(ch, world, prims, ops)
            if i > 0:
                ops.append((int(op), 2))
    elif isinstance(shape, Subtraction):
        _flatten(shape.a, world, prims, ops)
        _flatten(shape.b, world, prims, ops)
        ops.append((int(Op.SUBTRACT), 2))
    else:
        ops.append((int(Op.PUSH), len(prims)))
        prims.append((shape, world))


def _stack_depth(ops) -> int:
    depth = peak = 0
    for op, arg in ops:
        depth = depth + 1 if op == Op.PUSH else depth - arg + 1
        peak = max(peak, depth)
    return peak


def _pack_primitive(shape: Shape, world: Transform, grid_offset: int):
    ints = np.zeros(PRIM_I_WIDTH, np.int32)
    flts = np.zeros(PRIM_F_WIDTH, np.float64)
    flts[0:9] = world.R.T.reshape(-1)
    flts[9:12] = world.t
    par = flts[_PARAM:]
    if isinstance(shape, Plane):
        kind, par[0:3], par[3] = PrimitiveType.PLANE, shape.normal, shape.offset
    elif isinstance(shape, RoundedBox):
        kind, par[0:3], par[3] = PrimitiveType.ROUNDED_BOX, shape.half_extents, shape.radius
    elif isinstance(shape, Box):
        kind, par[0:3] = PrimitiveType.BOX, shape.half_extents
    elif isinstance(shape, Sphere):
        kind, par[0] = PrimitiveType.SPHERE, shape.radius
    elif isinstance(shape, Capsule):
        kind, par[0:2] = PrimitiveType.CAPSULE, (shape.radius, shape.half_height)
    elif isinstance(shape, Cylinder):
        kind, par[0:2] = PrimitiveType.CYLINDER, (shape.radius, shape.half_height)
    elif isinstance(shape, HollowCylinder):
        kind = PrimitiveType.HOLLOW_CYLINDER
        par[0:4] = (shape.inner_radius, shape.outer_radius, shape.half_height,
                    shape.bottom_thickness)
    elif isinstance(shape, GridSDF):
        kind, par[0:3], par[3] = PrimitiveType.GRID, shape.origin, shape.voxel_size
        ints[1] = grid_offset
        ints[2:5] = shape.dims
    else:
        raise TypeError(f"cannot pack shape type {type(shape).__name__}")
    ints[0] = int(kind)
    return ints, flts


@dataclasses.dataclass(frozen=True, eq=False)
class ColliderSet:
    """Colliders packed into flat numpy arrays (layouts in the module docstring)."""

    colliders: tuple[Collider, ...]
    ops: np.ndarray  # int32 (M, 2)
    prim_i: np.ndarray  # int32 (P, 5)
    prim_f: np.ndarray  # float32 (P, 20)
    grid: np.ndarray  # float32 (G,)
    coll_i: np.ndarray  # int32 (C, 2)
    coll_f: np.ndarray  # float32 (C, 8)

    @property
    def num_colliders(self) -> int:
        return len(self.colliders)

    @staticmethod
    def from_colliders(colliders: Sequence[Collider]) -> "ColliderSet":
        colliders = tuple(colliders)
        _require(all(isinstance(c, Collider) for c in colliders), "expected Collider objects")
        ops_all, prim_i, prim_f, grids = [], [], [], []
        coll_i = np.zeros((max(len(colliders), 1), 2), np.int32)
        coll_f = np.zeros((max(len(colliders), 1), COLL_F_WIDTH), np.float32)
        grid_len = 0
        for ci, col in enumerate(colliders):
            prims, ops = [], []
            _flatten(col.shape, _IDENTITY, prims, ops)
            depth = _stack_depth(ops)
            _require(depth <= MAX_STACK,
                     f"collider {ci} ({col.name!r}) needs a CSG stack of {depth} > {MAX_STACK};"
                     " use n-ary Union/Intersection or a flatter tree")
            base = len(prim_i)
            coll_i[ci] = (len(ops_all), len(ops))
            for op, arg in ops:
                ops_all.append((op, arg + base if op == Op.PUSH else arg))
            for shape, world in prims:
                ints, flts = _pack_primitive(shape, world, grid_len)
                if isinstance(shape, GridSDF):
                    grids.append(shape.values.reshape(-1))
                    grid_len += shape.values.size
                prim_i.append(ints)
                prim_f.append(flts)
            box = col.shape.aabb()
            lo, hi = (np.full(3, -_BIG), np.full(3, _BIG)) if box is None else box
            coll_f[ci] = (col.mu_static, col.mu_kinetic, *lo, *hi)
        return ColliderSet(
            colliders=colliders,
            ops=np.asarray(ops_all or [(0, 0)], np.int32).reshape(-1, 2),
            prim_i=np.asarray(prim_i or [np.zeros(PRIM_I_WIDTH)], np.int32),
            prim_f=np.asarray(prim_f or [np.zeros(PRIM_F_WIDTH)], np.float32),
            grid=np.concatenate(grids).astype(np.float32) if grids else np.zeros(1, np.float32),
            coll_i=coll_i,
            coll_f=coll_f,
        )

    def sdf_and_grad(self, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Numpy reference of :func:`query`: min distance (N,), gradient (N, 3), index (N,)."""
        p = _points(points)
        d = np.full(len(p), _BIG)
        g = np.tile([0.0, 0.0, 1.0], (len(p), 1))
        idx = np.full(len(p), -1, np.int32)
        for ci, col in enumerate(self.colliders):
            dc, gc = col.shape.sdf_and_grad(p)
            better = dc < d
            d, g = np.where(better, dc, d), np.where(better[:, None], gc, g)
            idx = np.where(better, ci, idx)
        return d, g, idx

    def upload(self) -> "ColliderArrays":
        """Copy the arrays to Taichi ndarrays (needs ``taichi_garment.init``)."""
        generation = runtime.require_init()
        arrays = {}
        for name, dtype in (("ops", ti.i32), ("prim_i", ti.i32), ("prim_f", ti.f32),
                            ("grid", ti.f32), ("coll_i", ti.i32), ("coll_f", ti.f32)):
            host = getattr(self, name)
            nd = ti.ndarray(dtype, shape=host.shape)
            nd.from_numpy(host)
            arrays[name] = nd
        return ColliderArrays(num_colliders=self.num_colliders, generation=generation, **arrays)


@dataclasses.dataclass(frozen=True, eq=False)
class ColliderArrays:
    """Device copies of a :class:`ColliderSet`; pass ``*args`` to :func:`eval_collider`."""

    num_colliders: int
    generation: int
    ops: ti.Ndarray
    prim_i: ti.Ndarray
    prim_f: ti.Ndarray
    grid: ti.Ndarray
    coll_i: ti.Ndarray
    coll_f: ti.Ndarray

    @property
    def args(self) -> tuple:
        """``(ops, prim_i, prim_f, grid, coll_i, coll_f)`` in kernel-argument order."""
        return (self.ops, self.prim_i, self.prim_f, self.grid, self.coll_i, self.coll_f)

    def update(self, colliders: ColliderSet) -> None:
        """Overwrite in place with a set of identical structure (e.g. moved colliders)."""
        runtime.check_generation(self.generation, "ColliderArrays")
        for name in ("ops", "prim_i", "prim_f", "grid", "coll_i", "coll_f"):
            host = getattr(colliders, name)
            nd = getattr(self, name)
            _require(tuple(nd.shape) == host.shape,
                     f"update: {name} shape {host.shape} != uploaded {tuple(nd.shape)}")
            nd.from_numpy(host)


# --------------------------------------------------------------------------------------
# Taichi evaluation

vec2 = ti.math.vec2
vec3 = ti.math.vec3
vec4 = ti.math.vec4


@ti.func
def _sgn3(v):
    return ti.select(v >= 0.0, 1.0, -1.0)


@ti.func
def _box_local(q, b):
    s = _sgn3(q)
    d = ti.abs(q) - b
    out = ti.max(d, 0.0)
    lo = out.norm()
    res = vec4(0.0)
    if lo > 0.0:
        g = out / lo * s
        res = vec4(lo, g.x, g.y, g.z)
    elif d.x >= d.y and d.x >= d.z:
        res = vec4(d.x, s.x, 0.0, 0.0)
    elif d.y >= d.z:
        res = vec4(d.y, 0.0, s.y, 0.0)
    else:
        res = vec4(d.z, 0.0, 0.0, s.z)
    return res


@ti.func
def _radial_dir(q):
    rho = ti.sqrt(q.x * q.x + q.y * q.y)
    u = vec2(1.0, 0.0)
    if rho > _EPS:
        u = vec2(q.x, q.y) / rho
    return rho, u


@ti.func
def _cylinder_local(q, r, h):
    rho, u = _radial_dir(q)
    sz = 1.0 if q.z >= 0.0 else -1.0
    d = vec2(rho - r, ti.abs(q.z) - h)
    out = ti.max(d, 0.0)
    lo = out.norm()
    val = 0.0
    g2 = vec2(0.0)
    if lo > 0.0:
        val = lo
        g2 = out / lo
    elif d.x >= d.y:
        val = d.x
        g2 = vec2(1.0, 0.0)
    else:
        val = d.y
        g2 = vec2(0.0, 1.0)
    return vec4(val, g2.x * u.x, g2.x * u.y, g2.y * sz)


@ti.func
def _seg_dist2_dir(x, a, b):
    """Squared distance from x to segment ab and the unit direction segment -> x."""
    ab = b - a
    s = ti.math.clamp((x - a).dot(ab) / ab.dot(ab), 0.0, 1.0)
    e = x - (a + s * ab)
    d2 = e.norm_sqr()
    nrm = vec2(ab.y, -ab.x).normalized()
    if (x - a).dot(nrm) < 0.0:
        nrm = -nrm
    g = nrm
    if (s <= 0.0 or s >= 1.0) and d2 > _EPS * _EPS:
        g = e / ti.sqrt(d2)
    return d2, g


@ti.func
def _hollow_local(q, ri, ro, h, t):
    rho, u = _radial_dir(q)
    x = vec2(rho, q.z)
    best = _BIG
    g2 = vec2(0.0, 1.0)
    # Profile boundary (rho, z); same vertex order as _hollow_segments.
    vs = ti.Matrix([[0.0, -h], [ro, -h], [ro, h], [ri, h], [ri, -h + t], [0.0, -h + t]])
    for k in ti.static(range(5)):
        d2, g = _seg_dist2_dir(x, vec2(vs[k, 0], vs[k, 1]), vec2(vs[k + 1, 0], vs[k + 1, 1]))
        if d2 < best:
            best = d2
            g2 = g
    inside = rho <= ro and ti.abs(q.z) <= h and not (rho < ri and q.z > -h + t)
    sgn = -1.0 if inside else 1.0
    g2 *= sgn
    return vec4(sgn * ti.sqrt(best), g2.x * u.x, g2.x * u.y, g2.y)


@ti.func
def _grid_local(q, k, prim_i: ti.template(), prim_f: ti.template(), grid: ti.template()):
    off = prim_i[k, 1]
    ny = prim_i[k, 3]
    nz = prim_i[k, 4]
    nmax = ti.Vector([prim_i[k, 2] - 1, ny - 1, nz - 1], dt=ti.i32)
    o = vec3(prim_f[k, _PARAM], prim_f[k, _PARAM + 1], prim_f[k, _PARAM + 2])
    h = prim_f[k, _PARAM + 3]
    u = (q - o) / h
    uc = ti.math.clamp(u, 0.0, ti.cast(nmax, ti.f32))
    i0 = ti.min(ti.cast(ti.floor(uc), ti.i32), nmax - 1)
    f = uc - ti.cast(i0, ti.f32)
    c = ti.Vector.zero(ti.f32, 8)
    for a in ti.static(range(2)):
        for b in ti.static(range(2)):
            for e in ti.static(range(2)):
                c[a * 4 + b * 2 + e] = grid[off + ((i0.x + a) * ny + i0.y + b) * nz + i0.z + e]
    fx, fy, fz = f.x, f.y, f.z
    c00 = c[0] * (1 - fx) + c[4] * fx
    c01 = c[1] * (1 - fx) + c[5] * fx
    c10 = c[2] * (1 - fx) + c[6] * fx
    c11 = c[3] * (1 - fx) + c[7] * fx
    c0 = c00 * (1 - fy) + c10 * fy
    c1 = c01 * (1 - fy) + c11 * fy
    val = c0 * (1 - fz) + c1 * fz
    gx = ((c[4] - c[0]) * (1 - fy) + (c[6] - c[2]) * fy) * (1 - fz) + (
        (c[5] - c[1]) * (1 - fy) + (c[7] - c[3]) * fy
    ) * fz
    g = vec3(gx, (c10 - c00) * (1 - fz) + (c11 - c01) * fz, c1 - c0) / h
    # Clamped axes contribute the box distance's gradient instead of the trilinear one.
    for j in ti.static(range(3)):
        if u[j] < 0.0 or u[j] > nmax[j]:
            g[j] = 0.0
    e = (u - uc) * h
    de = e.norm()
    if de > 0.0:
        g += e / de
    gn = g.norm()
    if gn > _EPS:
        g /= gn
    else:
        g = vec3(0.0, 0.0, 1.0)
    return vec4(val + de, g.x, g.y, g.z)


@ti.func
def eval_primitive(k, p, prim_i: ti.template(), prim_f: ti.template(), grid: ti.template()):
    """vec4(signed distance m, unit outward world gradient) of primitive ``k`` at world p."""
    rt = ti.Matrix.zero(ti.f32, 3, 3)
    for i in ti.static(range(3)):
        for j in ti.static(range(3)):
            rt[i, j] = prim_f[k, 3 * i + j]
    q = rt @ (p - vec3(prim_f[k, 9], prim_f[k, 10], prim_f[k, 11]))
    kind = prim_i[k, 0]
    a0 = prim_f[k, _PARAM]
    a1 = prim_f[k, _PARAM + 1]
    a2 = prim_f[k, _PARAM + 2]
    a3 = prim_f[k, _PARAM + 3]
    r = vec4(_BIG, 0.0, 0.0, 1.0)
    if kind == _T_PLANE:
        n = vec3(a0, a1, a2)
        r = vec4(n.dot(q) - a3, n.x, n.y, n.z)
    elif kind == _T_BOX:
        r = _box_local(q, vec3(a0, a1, a2))
    elif kind == _T_ROUNDED_BOX:
        r = _box_local(q, vec3(a0, a1, a2) - a3)
        r[0] -= a3
    elif kind == _T_SPHERE or kind == _T_CAPSULE:
        # A sphere is a capsule with a zero-length core.
        hh = a1 if kind == _T_CAPSULE else 0.0
        v = vec3(q.x, q.y, q.z - ti.math.clamp(q.z, -hh, hh))
        n = v.norm()
        g = vec3(0.0, 0.0, 1.0) if kind == _T_SPHERE else vec3(1.0, 0.0, 0.0)
        if n > _EPS:
            g = v / n
        r = vec4(n - a0, g.x, g.y, g.z)
    elif kind == _T_CYLINDER:
        r = _cylinder_local(q, a0, a1)
    elif kind == _T_HOLLOW:
        r = _hollow_local(q, a0, a1, a2, a3)
    elif kind == _T_GRID:
        r = _grid_local(q, k, prim_i, prim_f, grid)
    gw = rt.transpose() @ vec3(r[1], r[2], r[3])
    return vec4(r[0], gw.x, gw.y, gw.z)


@ti.func
def _stack_row(stack, i):
    return vec4(stack[i, 0], stack[i, 1], stack[i, 2], stack[i, 3])


@ti.func
def eval_collider(
    c,
    p,
    ops: ti.template(),
    prim_i: ti.template(),
    prim_f: ti.template(),
    grid: ti.template(),
    coll_i: ti.template(),
):
    """vec4(signed distance m, unit outward world gradient) of collider ``c`` at world p.

    Call it inside a parallel loop: its op loop is serial only when nested.
    """
    start = coll_i[c, 0]
    count = coll_i[c, 1]
    stack = ti.Matrix.zero(ti.f32, MAX_STACK, 4)
    sp = 0
    for k in range(start, start + count):
        op = ops[k, 0]
        arg = ops[k, 1]
        res = vec4(0.0)
        if op == _OP_PUSH:
            res = eval_primitive(arg, p, prim_i, prim_f, grid)
        elif op == _OP_SUBTRACT:
            a = _stack_row(stack, sp - 2)
            b = _stack_row(stack, sp - 1)
            res = a
            if -b[0] > a[0]:
                res = -b
            sp -= 2
        else:
            # Deepest operand first, so ties resolve to the earliest child as in numpy.
            res = _stack_row(stack, sp - arg)
            for m in range(1, arg):
                cand = _stack_row(stack, sp - arg + m)
                if (op == _OP_UNION and cand[0] < res[0]) or (
                    op == _OP_INTERSECT and cand[0] > res[0]
                ):
                    res = cand
            sp -= arg
        for j in ti.static(range(4)):
            stack[sp, j] = res[j]
        sp += 1
    return _stack_row(stack, 0)


@ti.func
def aabb_distance(c, p, coll_f: ti.template()):
    """Distance (m) from world p to collider c's AABB, 0 inside: a lower bound of its sdf
    outside the box, so particles farther than their contact margin can skip the collider."""
    lo = vec3(coll_f[c, 2], coll_f[c, 3], coll_f[c, 4])
    hi = vec3(coll_f[c, 5], coll_f[c, 6], coll_f[c, 7])
    return (ti.max(lo - p, 0.0) + ti.max(p - hi, 0.0)).norm()


@ti.func
def closest_collider(
    p,
    num_colliders,
    ops: ti.template(),
    prim_i: ti.template(),
    prim_f: ti.template(),
    grid: ti.template(),
    coll_i: ti.template(),
    coll_f: ti.template(),
):
    """(vec4(distance m, world gradient), index) of the nearest collider; (1e30, -1) if none."""
    best = vec4(_BIG, 0.0, 0.0, 1.0)
    idx = -1
    for c in range(num_colliders):
        # Outside its AABB a collider is at least that far away (GridSDFs: if their border
        # values are >= 0), so it cannot beat a closer one already found.
        box = aabb_distance(c, p, coll_f)
        if box <= 0.0 or box < best[0]:
            r = eval_collider(c, p, ops, prim_i, prim_f, grid, coll_i)
            if r[0] < best[0]:
                best = r
                idx = c
    return best, idx


@ti.kernel
def _query_kernel(
    points: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out_d: ti.types.ndarray(dtype=ti.f32, ndim=1),
    out_g: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out_i: ti.types.ndarray(dtype=ti.i32, ndim=1),
    num_colliders: ti.i32,
    ops: ti.types.ndarray(dtype=ti.i32, ndim=2),
    prim_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
    prim_f: ti.types.ndarray(dtype=ti.f32, ndim=2),
    grid: ti.types.ndarray(dtype=ti.f32, ndim=1),
    coll_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
    coll_f: ti.types.ndarray(dtype=ti.f32, ndim=2),
):
    for i in range(points.shape[0]):
        p = vec3(points[i, 0], points[i, 1], points[i, 2])
        r, c = closest_collider(p, num_colliders, ops, prim_i, prim_f, grid, coll_i, coll_f)
        out_d[i] = r[0]
        for j in ti.static(range(3)):
            out_g[i, j] = r[j + 1]
        out_i[i] = c


@ti.kernel
def _eval_one_kernel(
    points: ti.types.ndarray(dtype=ti.f32, ndim=2),
    out: ti.types.ndarray(dtype=ti.f32, ndim=2),
    c: ti.i32,
    ops: ti.types.ndarray(dtype=ti.i32, ndim=2),
    prim_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
    prim_f: ti.types.ndarray(dtype=ti.f32, ndim=2),
    grid: ti.types.ndarray(dtype=ti.f32, ndim=1),
    coll_i: ti.types.ndarray(dtype=ti.i32, ndim=2),
):
    for i in range(points.shape[0]):
        p = vec3(points[i, 0], points[i, 1], points[i, 2])
        r = eval_collider(c, p, ops, prim_i, prim_f, grid, coll_i)
        for j in ti.static(range(4)):
            out[i, j] = r[j]


def query(colliders: ColliderArrays, points) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Nearest collider at world points (N, 3) m, evaluated in Taichi.

    Returns:
        values (N,) float32 signed distance, m (1e30 with no colliders); grads (N, 3)
        float32 unit outward gradient; collider_index (N,) int32 (-1 with no colliders).
    """
    runtime.check_generation(colliders.generation, "ColliderArrays")
    p = np.ascontiguousarray(_points(points), dtype=np.float32)
    n = len(p)
    d = np.zeros(n, np.float32)
    g = np.zeros((n, 3), np.float32)
    idx = np.zeros(n, np.int32)
    if n:
        a = colliders
        _query_kernel(p, d, g, idx, a.num_colliders, a.ops, a.prim_i, a.prim_f, a.grid,
                      a.coll_i, a.coll_f)
    return d, g, idx


def query_collider(colliders: ColliderArrays, index: int, points) -> tuple[np.ndarray, np.ndarray]:
    """One collider's Taichi sdf (N,) and gradient (N, 3) at world points (N, 3) m."""
    runtime.check_generation(colliders.generation, "ColliderArrays")
    _require(0 <= index < colliders.num_colliders, f"collider index {index} out of range")
    p = np.ascontiguousarray(_points(points), dtype=np.float32)
    out = np.zeros((len(p), 4), np.float32)
    if len(p):
        a = colliders
        _eval_one_kernel(p, out, int(index), a.ops, a.prim_i, a.prim_f, a.grid, a.coll_i)
    return out[:, 0], out[:, 1:]


__all__ = [
    "MAX_STACK",
    "Box",
    "Capsule",
    "Collider",
    "ColliderArrays",
    "ColliderSet",
    "Cylinder",
    "GridSDF",
    "HollowCylinder",
    "Intersection",
    "Op",
    "Plane",
    "PrimitiveType",
    "RoundedBox",
    "Shape",
    "Sphere",
    "Subtraction",
    "Transform",
    "Union",
    "aabb_distance",
    "closest_collider",
    "eval_collider",
    "eval_primitive",
    "intersection",
    "marching_tetrahedra",
    "mesh_signed_distance",
    "query",
    "query_collider",
    "subtract",
    "union",
]
