"""Mesh edges passing through triangles, counted on the device after every frame.

The solver's crossing guard (``SolverConfig.crossing_guard``) runs again, with more
substeps, a frame that made an edge pass through a triangle; this module finds such
edges fast enough to look after every frame (~17 ms for a 6k-particle pile on 2 cores,
where :func:`taichi_garment.diagnostics.count_crossings` takes ~0.7 s). The test is that
one: an edge PQ crosses triangle ABC, sharing no vertex with it, when P and Q lie strictly
on opposite sides of ABC's plane and the line PQ passes strictly inside ABC, in float64
from the float32 positions; an edge or triangle with a disabled particle takes no part.

Candidates come from a hash grid of cells about as wide as the typical rest edge: each
triangle is listed in every cell its bounding box overlaps, and each edge tests the
triangles listed in the cells its own box overlaps whose boxes overlap it (an edge through
a triangle meets it at a point inside both boxes, so they share a cell). The grid is built
by a serial counting sort, so its buckets list triangles in index order, and a flag is a
pure function of the positions: the same positions, the same flags.
"""

import math

import numpy as np
import taichi as ti

from taichi_garment import kernels
from taichi_garment.diagnostics import mesh_edges
from taichi_garment.kernels import IArr, IVec2Arr, Vec3Arr, Vec3Arr2
from taichi_garment.launch import Launcher
from taichi_garment.model import _ndarray

IVec3Arr = ti.types.ndarray(dtype=ti.math.ivec3, ndim=1)
#: Cells a triangle's box may span to be listed in them; a larger one (stretched to many
#: times the typical edge) goes into a short list that every edge tests.
MAX_TRIANGLE_CELLS = 512
#: m: a particle farther from the origin takes no part (a diverged state, which the
#: solver's divergence check reports after the frame; NaN fails the test too).
MAX_COORDINATE = 1e3


@ti.func
def _testable(p):
    """Whether point p (m) is finite and within MAX_COORDINATE of the origin."""
    return ti.abs(p[0]) < MAX_COORDINATE and ti.abs(p[1]) < MAX_COORDINATE and (
        ti.abs(p[2]) < MAX_COORDINATE)


@ti.func
def _orient(a, b, c, d):
    """Signed volume det[b - a, c - a, d - a] of four float64 points."""
    return (b - a).dot((c - a).cross(d - a))


@ti.func
def _pierces(p, q, a, b, c):
    """Whether segment pq passes strictly through triangle abc (float64 points)."""
    result = False
    if _orient(a, b, c, p) * _orient(a, b, c, q) < 0.0:
        o1 = _orient(p, q, a, b)
        o2 = _orient(p, q, b, c)
        o3 = _orient(p, q, c, a)
        result = (o1 > 0.0 and o2 > 0.0 and o3 > 0.0) or (o1 < 0.0 and o2 < 0.0 and o3 < 0.0)
    return result


@ti.func
def _edge_pierces(p, q, lo, hi, i, j, v, t_lo, t_hi, x: ti.template()):
    """Whether edge ij (float64 ends p, q; box lo, hi m) passes through triangle v
    (ivec3; box t_lo, t_hi m): their boxes overlap, they share no vertex, and the exact
    test says so."""
    result = False
    apart = (lo[0] > t_hi[0] or lo[1] > t_hi[1] or lo[2] > t_hi[2]
             or hi[0] < t_lo[0] or hi[1] < t_lo[1] or hi[2] < t_lo[2])
    shares = v[0] == i or v[1] == i or v[2] == i or v[0] == j or v[1] == j or v[2] == j
    if not apart and not shares:
        result = _pierces(p, q, ti.cast(x[v[0]], ti.f64), ti.cast(x[v[1]], ti.f64),
                          ti.cast(x[v[2]], ti.f64))
    return result


@ti.func
def _cell_span(lo, hi, inv_cell):
    """First and last cell (ivec3) of the box [lo, hi] m."""
    return kernels._cell_of(lo, inv_cell), kernels._cell_of(hi, inv_cell)


@ti.kernel
def flag_crossings(
    x: Vec3Arr,
    enabled: IArr,
    edges: IVec2Arr,
    triangles: IVec3Arr,
    flags_before: IArr,
    inv_cell: ti.f32,
    boxes: Vec3Arr2,
    entry_start: IArr,
    entries: IVec2Arr,
    bucket_start: IArr,
    bucket_items: IArr,
    sorted_boxes: Vec3Arr,
    sorted_triangles: IVec3Arr,
    oversized: IArr,
    flags: IArr,
    mask: ti.i32,
    serial: ti.template(),
) -> ti.i32:
    """Set ``flags[e]`` (E,) to 1 where edge e crosses a triangle, else 0, and return how
    many edges cross now that did not in ``flags_before`` (E,); or, where the grid needs
    more entries than ``entries`` holds, -(the entries needed) and no flag.

    The grid: cells of 1 / ``inv_cell`` m; each enabled triangle is listed in every cell
    its bounding box (``boxes`` (2, F) lo, hi m) overlaps, and each edge tests the
    triangles listed in the cells its own box overlaps whose boxes overlap it. Scratch:
    ``entry_start`` (F + 1,), ``entries`` (capacity,) (bucket, triangle),
    ``bucket_start`` (mask + 3,), ``bucket_items`` (capacity,), and the listed
    triangles' boxes and vertices in bucket order, ``sorted_boxes`` (2 capacity,) (lo, hi
    of each) and ``sorted_triangles`` (capacity,), so the edges' scans read contiguous
    memory; ``oversized`` (F + 1,): how many triangles span more than MAX_TRIANGLE_CELLS
    cells, then which (every edge tests them). ``serial``: every loop on the calling
    thread (for a Solver of SpringSchedule.SERIAL: waking the thread pool for a small
    model's loops cost more than they do, and slowed the frame launch after them).
    """
    ti.loop_config(serialize=serial)
    for t in range(triangles.shape[0]):
        v = triangles[t]
        lo = ti.min(x[v[0]], x[v[1]], x[v[2]])
        hi = ti.max(x[v[0]], x[v[1]], x[v[2]])
        boxes[0, t] = lo
        boxes[1, t] = hi
        count = 0
        if (enabled[v[0]] != 0 and enabled[v[1]] != 0 and enabled[v[2]] != 0
                and _testable(lo) and _testable(hi)):
            first, last = _cell_span(lo, hi, inv_cell)
            span = last - first + 1
            count = -1  # oversized
            if (span <= MAX_TRIANGLE_CELLS).all():  # each axis first: no int32 overflow
                if span[0] * span[1] * span[2] <= MAX_TRIANGLE_CELLS:
                    count = span[0] * span[1] * span[2]
        entry_start[t + 1] = count
    needed = 0
    ti.loop_config(serialize=True)
    for _ in range(1):
        oversized[0] = 0
        for t in range(triangles.shape[0]):
            count = entry_start[t + 1]
            if count < 0:
                oversized[0] += 1
                oversized[oversized[0]] = t
                count = 0
            entry_start[t + 1] = entry_start[t] + count
        needed = entry_start[triangles.shape[0]]
    fits = needed <= entries.shape[0]
    ti.loop_config(serialize=serial)
    for t in range(triangles.shape[0]):
        if fits and entry_start[t + 1] > entry_start[t]:
            first, last = _cell_span(boxes[0, t], boxes[1, t], inv_cell)
            slot = entry_start[t]
            for cz in range(first[2], last[2] + 1):
                for cy in range(first[1], last[1] + 1):
                    for cx in range(first[0], last[0] + 1):
                        b = kernels._bucket(ti.math.ivec3(cx, cy, cz), mask)
                        entries[slot] = ti.math.ivec2(b, t)
                        slot += 1
    # Counting sort of the entries by bucket, serial: bucket b then lists its triangles
    # in index order in bucket_items[bucket_start[b]:bucket_start[b + 1]].
    ti.loop_config(serialize=True)
    for b in range(mask + 3):
        bucket_start[b] = 0
    ti.loop_config(serialize=True)
    for k in range(needed):
        if fits:
            bucket_start[entries[k][0] + 2] += 1
    ti.loop_config(serialize=True)
    for b in range(2, mask + 3):
        bucket_start[b] += bucket_start[b - 1]
    ti.loop_config(serialize=True)
    for k in range(needed):
        if fits:
            b = entries[k][0]  # bucket_start[b + 1] is the next free slot of bucket b
            bucket_items[bucket_start[b + 1]] = entries[k][1]
            bucket_start[b + 1] += 1
    ti.loop_config(serialize=serial)
    for k in range(needed):
        if fits:
            t = bucket_items[k]
            sorted_boxes[2 * k] = boxes[0, t]
            sorted_boxes[2 * k + 1] = boxes[1, t]
            sorted_triangles[k] = triangles[t]
    new = 0
    ti.loop_config(serialize=serial)
    for e in range(edges.shape[0]):
        i, j = edges[e][0], edges[e][1]
        hit = 0
        lo = ti.min(x[i], x[j])
        hi = ti.max(x[i], x[j])
        if fits and enabled[i] != 0 and enabled[j] != 0 and _testable(lo) and _testable(hi):
            p = ti.cast(x[i], ti.f64)
            q = ti.cast(x[j], ti.f64)
            for m in range(oversized[0]):
                t = oversized[m + 1]
                if _edge_pierces(p, q, lo, hi, i, j, triangles[t], boxes[0, t], boxes[1, t], x):
                    hit = 1
            first, last = _cell_span(lo, hi, inv_cell)
            for cz in range(first[2], last[2] + 1):
                for cy in range(first[1], last[1] + 1):
                    for cx in range(first[0], last[0] + 1):
                        b = kernels._bucket(ti.math.ivec3(cx, cy, cz), mask)
                        for k in range(bucket_start[b], bucket_start[b + 1]):
                            if hit == 0 and _edge_pierces(
                                    p, q, lo, hi, i, j, sorted_triangles[k],
                                    sorted_boxes[2 * k], sorted_boxes[2 * k + 1], x):
                                hit = 1
        flags[e] = hit
        if hit != 0 and flags_before[e] == 0:
            new += 1
    if not fits:
        new = -needed
    return new


class CrossingFlags:
    """Which mesh edges of a Model's garments cross a triangle, kept on the device.

    :meth:`update` flags the edges at some positions and returns how many cross that did
    not at the last :meth:`keep`, which makes the last update the one to compare with.
    Before any ``keep``, no edge counts as crossing.
    """

    def __init__(self, rest_positions: np.ndarray, triangles: np.ndarray, *,
                 serial: bool = False):
        triangles = np.asarray(triangles, np.int64)
        edges = mesh_edges(triangles)
        self.edges = edges
        """(E,2) particle indices of the mesh edges (low first), one per flag."""
        self._serial = bool(serial)  # see flag_crossings
        self._flag = Launcher(flag_crossings)
        rest = np.asarray(rest_positions, np.float64)
        lengths = np.linalg.norm(rest[edges[:, 0]] - rest[edges[:, 1]], axis=1)
        # Cells of about the typical edge: a triangle's box spans a few, and a cell lists
        # the few layers through it; from the rest shape, so the grid never depends on
        # how far a frame stretched the cloth.
        self._inv_cell = 1.0 / max(float(np.median(lengths)) if lengths.size else 1.0, 1e-4)
        num_tris = max(int(triangles.shape[0]), 1)
        self._edges = _ndarray(edges.astype(np.int32), ti.i32, 2)
        self._triangles = _ndarray(triangles.astype(np.int32), ti.i32, 3)
        self._flags = [ti.ndarray(ti.i32, shape=max(len(edges), 1)) for _ in range(2)]
        for f in self._flags:
            f.fill(0)
        self._ref = 0  # the flags later updates compare with (all 0 at first)
        self._now = 0  # the flags of the last update
        buckets = 1 << max(10, int(math.ceil(math.log2(4 * num_tris))))
        self._mask = buckets - 1
        self._boxes = ti.ndarray(ti.math.vec3, shape=(2, num_tris))
        self._entry_start = ti.ndarray(ti.i32, shape=num_tris + 1)
        self._entry_start.fill(0)
        self._bucket_start = ti.ndarray(ti.i32, shape=buckets + 2)
        self._oversized = ti.ndarray(ti.i32, shape=num_tris + 1)
        self._grow(8 * num_tris)

    def _grow(self, capacity: int) -> None:
        self._entries = ti.ndarray(ti.math.ivec2, shape=capacity)
        self._bucket_items = ti.ndarray(ti.i32, shape=capacity)
        self._sorted_boxes = ti.ndarray(ti.math.vec3, shape=2 * capacity)
        self._sorted_triangles = ti.ndarray(ti.math.ivec3, shape=capacity)

    def update(self, x, enabled) -> int:
        """Flag the edges crossing at positions ``x`` (N,) vec3 ndarray m of the particles
        ``enabled`` (N,) i32 ndarray; return how many cross that did not at the last keep."""
        self._now = 1 - self._ref
        while True:
            new = int(self._flag(
                x, enabled, self._edges, self._triangles, self._flags[self._ref],
                self._inv_cell, self._boxes, self._entry_start, self._entries,
                self._bucket_start, self._bucket_items, self._sorted_boxes,
                self._sorted_triangles, self._oversized, self._flags[self._now], self._mask,
                self._serial,
            ))  # fmt: skip
            if new >= 0:
                return new
            self._grow(int(-new * 1.25) + 1)  # stretched triangles span more cells

    def keep(self) -> None:
        """Compare later updates with the last one."""
        self._ref = self._now

    def crossing(self) -> np.ndarray:
        """(C,2) the edges that crossed at the last update."""
        return self.edges[self._flags[self._now].to_numpy()[: len(self.edges)] != 0]


__all__ = ["CrossingFlags", "flag_crossings"]
