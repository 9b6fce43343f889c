"""Scene colliders: shapes with friction, packed for the solver, evaluated in Taichi.

A :class:`Collider` is a :mod:`taichi_garment.geometry` shape (numpy reference SDF, CSG,
mesh grids) plus Coulomb friction. The shape classes are re-exported here, so a scene can
write ``colliders.Collider(colliders.Plane(...))``.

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

from taichi_garment import runtime
from taichi_garment.geometry import (
    DIRECTION_EPS,
    IDENTITY,
    Box,
    Capsule,
    Cylinder,
    GridSDF,
    HollowCylinder,
    Intersection,
    Plane,
    RoundedBox,
    Shape,
    Sphere,
    Subtraction,
    Transform,
    Union,
    intersection,
    marching_tetrahedra,
    mesh_signed_distance,
    subtract,
    union,
)
from taichi_garment.validation import as_points, require

MAX_STACK = 8
"""Deepest CSG operand stack a collider program may need (Taichi local array size)."""

PRIM_I_WIDTH = 5
PRIM_F_WIDTH = 20
COLL_F_WIDTH = 8
_PARAM = 12  # first parameter column of prim_f
_BIG = 1.0e30  # "unbounded" distance/aabb in float32 kernels
_EPS = DIRECTION_EPS  # the Taichi funcs' copy: Taichi folds module globals into kernels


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
        require(isinstance(self.shape, Shape), "shape must be a Shape")
        mu = float(self.friction)
        require(math.isfinite(mu) and mu >= 0, "friction must be a finite float >= 0")
        object.__setattr__(self, "friction", mu)
        if self.static_friction is not None:
            ms = float(self.static_friction)
            require(math.isfinite(ms) and ms >= mu, "static_friction must be >= friction")
            object.__setattr__(self, "static_friction", ms)
        require(isinstance(self.name, str), "name must be a str")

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
        require(all(isinstance(c, Collider) for c in colliders), "expected Collider objects")
        ops_all, prim_i, prim_f, grids = [], [], [], []
        coll_i = np.zeros((max(len(colliders), 1), 2), np.int32)
        coll_f = np.zeros((max(len(colliders), 1), COLL_F_WIDTH), np.float32)
        grid_len = 0
        for ci, col in enumerate(colliders):
            prims, ops = [], []
            _flatten(col.shape, IDENTITY, prims, ops)
            depth = _stack_depth(ops)
            require(depth <= MAX_STACK,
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
        p = as_points(points)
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
    version: int = 0
    """How many times :meth:`update` overwrote the arrays (solvers drop what they cached)."""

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
            require(tuple(nd.shape) == host.shape,
                     f"update: {name} shape {host.shape} != uploaded {tuple(nd.shape)}")
            nd.from_numpy(host)
        object.__setattr__(self, "version", self.version + 1)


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
    result = vec4(0.0)
    if count == 1:
        # One primitive (most colliders): no operand stack to go through.
        result = eval_primitive(ops[start, 1], p, prim_i, prim_f, grid)
    else:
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
        result = _stack_row(stack, 0)
    return result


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
    p = np.ascontiguousarray(as_points(points), dtype=np.float32)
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
    require(0 <= index < colliders.num_colliders, f"collider index {index} out of range")
    p = np.ascontiguousarray(as_points(points), dtype=np.float32)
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
