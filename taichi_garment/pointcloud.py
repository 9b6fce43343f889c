"""Point clouds from rendered views: exact farthest point sampling (Taichi) and the
fixed-size :class:`PointCloud` observation.

Farthest point sampling sorts the points along a Morton curve into buckets with bounding
boxes; a bucket is revisited only when the newest sample can lower its largest
min-distance, which makes the greedy (exact) algorithm about ``O(M log M + n M / 1000)``.
"""


import dataclasses
from typing import Final

import numpy as np
import taichi as ti

from taichi_garment.camera import LabelFilter, LabelSelector, RenderResult
from taichi_garment.runtime import ensure_init

_FPS_LEAF: Final[int] = 32  # points per bucket
_FPS_GROUP: Final[int] = 32  # buckets per super-bucket


@ti.func
def _spread_bits(x):
    # Insert two zero bits between each of the 10 low bits of x (Morton interleave).
    x = (x | (x << 16)) & 0x030000FF
    x = (x | (x << 8)) & 0x0300F00F
    x = (x | (x << 4)) & 0x030C30C3
    x = (x | (x << 2)) & 0x09249249
    return x


@ti.kernel
def _morton_kernel(
    pts: ti.types.ndarray(dtype=ti.f64, ndim=2),
    bounds: ti.types.ndarray(dtype=ti.f64, ndim=2),
    code: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    """pts: (M, 3); bounds: (2, 3) scratch (min, max); code: (M,) 30-bit Morton codes."""
    for _ in range(1):  # a serial pass is faster than a contended parallel reduction here
        for k in ti.static(range(3)):
            bounds[0, k] = pts[0, k]
            bounds[1, k] = pts[0, k]
        for i in range(pts.shape[0]):
            for k in ti.static(range(3)):
                bounds[0, k] = ti.min(bounds[0, k], pts[i, k])
                bounds[1, k] = ti.max(bounds[1, k], pts[i, k])
    for i in range(pts.shape[0]):
        span = ti.max(
            bounds[1, 0] - bounds[0, 0], bounds[1, 1] - bounds[0, 1], bounds[1, 2] - bounds[0, 2]
        )
        scale = 1023.0 / ti.max(span, 1e-12)
        c = 0
        for k in ti.static(range(3)):
            q = ti.min(ti.max(ti.cast((pts[i, k] - bounds[0, k]) * scale, ti.i32), 0), 1023)
            c |= _spread_bits(q) << k
        code[i] = c


@ti.kernel
def _bounds_kernel(
    pts: ti.types.ndarray(dtype=ti.f64, ndim=2),
    starts: ti.types.ndarray(dtype=ti.i32, ndim=1),
    lo: ti.types.ndarray(dtype=ti.f64, ndim=2),
    hi: ti.types.ndarray(dtype=ti.f64, ndim=2),
):
    """Axis-aligned box (lo, hi: (B, 3)) of each run ``pts[starts[b]:starts[b + 1]]``."""
    for b in range(starts.shape[0] - 1):
        for k in ti.static(range(3)):
            lo[b, k] = pts[starts[b], k]
            hi[b, k] = pts[starts[b], k]
        for j in range(starts[b] + 1, starts[b + 1]):
            for k in ti.static(range(3)):
                lo[b, k] = ti.min(lo[b, k], pts[j, k])
                hi[b, k] = ti.max(hi[b, k], pts[j, k])


@ti.func
def _box_gap2(lo: ti.template(), hi: ti.template(), b, sx, sy, sz):
    """Squared distance from (sx, sy, sz) to box b (0 inside): a lower bound for any
    point in the box."""
    gx = ti.max(0.0, lo[b, 0] - sx, sx - hi[b, 0])
    gy = ti.max(0.0, lo[b, 1] - sy, sy - hi[b, 1])
    gz = ti.max(0.0, lo[b, 2] - sz, sz - hi[b, 2])
    return gx * gx + gy * gy + gz * gz


@ti.kernel
def _fps_kernel(
    pts: ti.types.ndarray(dtype=ti.f64, ndim=2),
    orig: ti.types.ndarray(dtype=ti.i32, ndim=1),
    starts: ti.types.ndarray(dtype=ti.i32, ndim=1),
    lo: ti.types.ndarray(dtype=ti.f64, ndim=2),
    hi: ti.types.ndarray(dtype=ti.f64, ndim=2),
    group_lo: ti.types.ndarray(dtype=ti.f64, ndim=2),
    group_hi: ti.types.ndarray(dtype=ti.f64, ndim=2),
    mind: ti.types.ndarray(dtype=ti.f64, ndim=1),
    bmax: ti.types.ndarray(dtype=ti.f64, ndim=1),
    barg: ti.types.ndarray(dtype=ti.i32, ndim=1),
    gmax: ti.types.ndarray(dtype=ti.f64, ndim=1),
    garg: ti.types.ndarray(dtype=ti.i32, ndim=1),
    first: ti.i32,
    leaf: ti.i32,
    group: ti.i32,
    out: ti.types.ndarray(dtype=ti.i32, ndim=1),
):
    """Exact greedy FPS over points sorted into buckets (``leaf`` points) grouped into
    super-buckets (``group`` buckets), each with a box and its largest min-distance.

    A box is revisited only if the new sample can be closer to it than its current largest
    min-distance; otherwise no point inside can change. Ties go to the smallest original
    index, matching ``np.argmax`` on the unsorted array.
    """
    nb = starts.shape[0] - 1
    ng = gmax.shape[0]
    for _ in range(1):  # one outer iteration: everything below runs serially
        cur = first
        for it in range(out.shape[0]):
            out[it] = orig[cur]
            mind[cur] = -1.0  # selected points can never be picked again
            cb = cur // leaf
            cg = cb // group
            sx = pts[cur, 0]
            sy = pts[cur, 1]
            sz = pts[cur, 2]
            best = 0
            for g in range(ng):
                if g == cg or _box_gap2(group_lo, group_hi, g, sx, sy, sz) < gmax[g]:
                    b0 = g * group
                    gbest = b0
                    for b in range(b0, ti.min(b0 + group, nb)):
                        if b == cb or _box_gap2(lo, hi, b, sx, sy, sz) < bmax[b]:
                            m = ti.cast(-3.0, ti.f64)
                            a = starts[b]
                            for j in range(starts[b], starts[b + 1]):
                                ex = pts[j, 0] - sx
                                ey = pts[j, 1] - sy
                                ez = pts[j, 2] - sz
                                mj = ti.min(mind[j], ex * ex + ey * ey + ez * ez)
                                mind[j] = mj
                                if mj > m or (mj == m and orig[j] < orig[a]):
                                    m = mj
                                    a = j
                            bmax[b] = m
                            barg[b] = a
                        if bmax[b] > bmax[gbest] or (
                            bmax[b] == bmax[gbest] and orig[barg[b]] < orig[barg[gbest]]
                        ):
                            gbest = b
                    gmax[g] = bmax[gbest]
                    garg[g] = barg[gbest]
                if gmax[g] > gmax[best] or (
                    gmax[g] == gmax[best] and orig[garg[g]] < orig[garg[best]]
                ):
                    best = g
            cur = garg[best]


def farthest_point_sample(
    points: np.ndarray,
    n: int,
    *,
    start: int | None = None,
    seed: int | np.random.Generator | None = None,
) -> np.ndarray:
    """Greedy farthest point sampling (exact, deterministic).

    Args:
        points: (M, 3) coordinates, m.
        n: number of samples, 0 <= n <= M.
        start: index of the first sample. If None, it is drawn from ``seed`` (an int or a
            numpy Generator); if both are None the first sample is index 0.

    Returns:
        (n,) int64 indices into ``points``, distinct, in selection order. Each next sample
        maximises the squared distance to the already selected set; ties pick the smallest
        index. Cost is about O(M log M + n * M / 1000) thanks to box pruning
        (~0.05 s for M = 100k, n = 4096 on one CPU core).
    """
    pts = np.ascontiguousarray(points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise ValueError(f"points must have shape (M, 3), got {pts.shape}")
    m = len(pts)
    n = int(n)
    if not (0 <= n <= m):
        raise ValueError(f"n must be in [0, {m}] for {m} points, got {n}")
    if m >= 2**31:
        raise ValueError("at most 2**31 - 1 points are supported")
    if not np.all(np.isfinite(pts)):
        raise ValueError("points contain NaN or inf")
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    if start is None:
        if seed is None:
            start = 0
        else:
            rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
            start = int(rng.integers(m))
    if not (0 <= int(start) < m):
        raise ValueError(f"start must be in [0, {m}), got {start}")
    ensure_init()
    code = np.empty(m, dtype=np.int32)
    _morton_kernel(pts, np.empty((2, 3)), code)
    # Any order works (ties are broken by original index in the kernel); the unstable
    # sort is several times faster than a stable one.
    order = np.argsort(code).astype(np.int32)
    sorted_pts = np.ascontiguousarray(pts[order])
    leaf, group = _FPS_LEAF, _FPS_GROUP
    starts = np.append(np.arange(0, m, leaf), m).astype(np.int32)
    nb = len(starts) - 1
    ng = -(-nb // group)
    lo, hi = np.empty((nb, 3)), np.empty((nb, 3))
    _bounds_kernel(sorted_pts, starts, lo, hi)
    group_starts = np.append(np.arange(0, m, leaf * group), m).astype(np.int32)
    group_lo, group_hi = np.empty((ng, 3)), np.empty((ng, 3))
    _bounds_kernel(sorted_pts, group_starts, group_lo, group_hi)
    inverse = np.empty(m, dtype=np.int64)
    inverse[order] = np.arange(m)
    out = np.zeros(n, dtype=np.int32)
    _fps_kernel(
        sorted_pts,
        order,
        starts,
        lo,
        hi,
        group_lo,
        group_hi,
        np.full(m, np.inf),
        np.full(nb, np.inf),
        starts[:-1].copy(),
        np.full(ng, np.inf),
        starts[:-1:group].copy(),
        int(inverse[int(start)]),
        leaf,
        group,
        out,
    )
    return out.astype(np.int64)


# --------------------------------------------------------------------------------------
# Observation
# --------------------------------------------------------------------------------------


class NoVisiblePointsError(ValueError):
    """Raised by :func:`observe_point_cloud` when no pixel passes the label filter."""


@dataclasses.dataclass(frozen=True, eq=False)
class PointCloud:
    """A fixed-size observation.

    Attributes:
        points: (n, 3) float32 world coordinates, m ((0, 3) for an empty cloud).
        garment_ids: (n,) int32 label of each point.
        num_visible: number of pixels that passed the label filter before sampling.
        padded: True when num_visible < n and samples were repeated (cycling the FPS order).
    """

    points: np.ndarray
    garment_ids: np.ndarray
    num_visible: int
    padded: bool

    def __post_init__(self):
        pts, ids = self.points, self.garment_ids
        if not isinstance(pts, np.ndarray) or pts.dtype != np.float32 or pts.ndim != 2:
            raise ValueError("points must be a float32 array of shape (n, 3)")
        if pts.shape[1] != 3:
            raise ValueError(f"points must have shape (n, 3), got {pts.shape}")
        if not isinstance(ids, np.ndarray) or ids.dtype != np.int32 or ids.shape != (len(pts),):
            raise ValueError(f"garment_ids must be int32 of shape ({len(pts)},)")
        if int(self.num_visible) < 0:
            raise ValueError("num_visible must be >= 0")

    @property
    def empty(self) -> bool:
        return self.num_visible == 0


def observe_point_cloud(
    render_result: RenderResult,
    n: int = 4096,
    seed: int | np.random.Generator = 0,
    *,
    label_filter: LabelSelector = LabelFilter.GARMENTS,
    allow_empty: bool = False,
) -> PointCloud:
    """FPS-subsample the visible points of a view into a fixed-size :class:`PointCloud`.

    Args:
        render_result: a :class:`RenderResult` (optionally noisy).
        n: number of output points (> 0).
        seed: picks the FPS start point (int or numpy Generator).
        label_filter: which pixels count as visible; garments (label >= 0) by default.
        allow_empty: when nothing is visible, return an empty (0, 3) cloud with
            ``num_visible == 0`` instead of raising :class:`NoVisiblePointsError`.
    """
    if int(n) <= 0:
        raise ValueError(f"n must be > 0, got {n}")
    n = int(n)
    points, labels = render_result.point_cloud(label_filter)
    num = len(points)
    if num == 0:
        if not allow_empty:
            raise NoVisiblePointsError("no visible points pass the label filter")
        return PointCloud(np.zeros((0, 3), np.float32), np.zeros(0, np.int32), 0, False)
    idx = farthest_point_sample(points, min(n, num), seed=seed)
    padded = num < n
    if padded:
        idx = idx[np.arange(n) % num]
    return PointCloud(points[idx].astype(np.float32), labels[idx].astype(np.int32), num, padded)


__all__ = ["NoVisiblePointsError", "PointCloud", "farthest_point_sample", "observe_point_cloud"]
