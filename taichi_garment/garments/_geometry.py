"""2-D pattern geometry: outline primitives, boundary resampling and well-shaped triangulation.

Everything here is in the flat pattern plane (x, y), metres. A pattern outline is a closed,
counter-clockwise chain of :class:`Segment` s; each segment is either sewn (``opening is None``)
or part of a named opening. :func:`mesh_outline` turns an outline into a triangle mesh whose
first ``n_boundary`` vertices are the resampled outline in order.

Triangulation is a conforming Delaunay (scipy) of the resampled outline plus a jittered hex
grid of interior points: boundary edges that Delaunay does not reproduce are split until it
does, so the result is bounded exactly by the outline and interior triangles are near-equilateral.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
from matplotlib.path import Path as _MplPath
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import Delaunay

_HEX_ROW = math.sqrt(3.0) / 2.0


@dataclasses.dataclass(frozen=True)
class Segment:
    """One piece of a pattern outline.

    Attributes:
        points: (k, 2) float64, m, k >= 2: a polyline, sampled densely if curved. Corners
            are kept only at segment ends, so a corner must start a new segment.
        opening: name of the opening this piece belongs to ("neck", "waist", ...), or None
            when the front and back layers are sewn together along it.
    """

    points: np.ndarray
    opening: str | None = None

    def __post_init__(self):
        pts = np.asarray(self.points, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 2 or len(pts) < 2:
            raise ValueError(f"segment points must be (k>=2, 2), got {pts.shape}")
        object.__setattr__(self, "points", pts)

    @property
    def length(self) -> float:
        """Arc length, m."""
        return float(np.linalg.norm(np.diff(self.points, axis=0), axis=1).sum())


def line(p, q, opening: str | None = None) -> Segment:
    """Straight segment from p to q (2-vectors, m)."""
    return Segment(np.array([p, q], dtype=np.float64), opening)


def bezier(p0, p1, p2, p3, opening: str | None = None, n: int = 32) -> Segment:
    """Cubic Bezier from p0 to p3 with control points p1, p2 (m), sampled at n + 1 points."""
    t = np.linspace(0.0, 1.0, n + 1)[:, None]
    p0, p1, p2, p3 = (np.asarray(p, dtype=np.float64) for p in (p0, p1, p2, p3))
    pts = (1 - t) ** 3 * p0 + 3 * (1 - t) ** 2 * t * p1 + 3 * (1 - t) * t**2 * p2 + t**3 * p3
    return Segment(pts, opening)


def arc(
    center, rx: float, ry: float, a0: float, a1: float, opening: str | None = None, n: int = 32
) -> Segment:
    """Elliptic arc around ``center`` with semi-axes rx, ry (m) from angle a0 to a1 (rad).

    a1 > a0 runs counter-clockwise, a1 < a0 clockwise.
    """
    t = np.linspace(a0, a1, n + 1)
    c = np.asarray(center, dtype=np.float64)
    return Segment(np.stack([c[0] + rx * np.cos(t), c[1] + ry * np.sin(t)], axis=1), opening)


def mirror_right_half(right: list[Segment]) -> list[Segment]:
    """Close a left-right symmetric outline from its right half.

    ``right`` runs counter-clockwise from a point on x = 0 (bottom) to a point on x = 0 (top)
    through x > 0; the mirror image through x < 0 closes the loop. Opening names ending in
    "_right" become "_left" on the mirrored side.
    """
    left = []
    for seg in reversed(right):
        pts = seg.points[::-1].copy()
        pts[:, 0] *= -1.0
        name = seg.opening
        if name is not None and name.endswith("_right"):
            name = name[: -len("_right")] + "_left"
        left.append(Segment(pts, name))
    return list(right) + left


def rotate_to_tag_change(segments: list[Segment]) -> list[Segment]:
    """Rotate a closed chain so that it starts where the opening tag changes.

    Then no opening wraps around the end of the list and every opening is one contiguous run.
    """
    n = len(segments)
    for i in range(n):
        if segments[i].opening != segments[i - 1].opening:
            return segments[i:] + segments[:i]
    return list(segments)


def signed_area(poly: np.ndarray) -> float:
    """Shoelace area of a closed polygon (n, 2), m^2; positive when counter-clockwise."""
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(np.roll(x, -1), y))


def _resample(points: np.ndarray, h: float, min_pieces: int = 1) -> np.ndarray:
    """Resample a polyline uniformly by arc length at spacing ~h; drop the last point."""
    seglen = np.linalg.norm(np.diff(points, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seglen)])
    n = max(min_pieces, int(round(s[-1] / h)))
    t = np.linspace(0.0, s[-1], n + 1)[:-1]
    return np.stack([np.interp(t, s, points[:, 0]), np.interp(t, s, points[:, 1])], axis=1)


def resample_outline(segments: list[Segment], h: float) -> tuple[np.ndarray, list[str | None]]:
    """Resample a closed outline at edge length ~h (m).

    Returns:
        points: (n, 2) m, counter-clockwise, segment ends kept exactly.
        edge_opening: n entries; entry i is the opening tag of the edge from point i to i + 1.
    """
    pts, tags = [], []
    for seg in segments:
        if seg.length <= 1e-9:
            continue
        # An opening one edge long would be the same edge in both layers, i.e. sewn shut.
        p = _resample(seg.points, h, 1 if seg.opening is None else 2)
        pts.append(p)
        tags.extend([seg.opening] * len(p))
    return np.concatenate(pts, axis=0), tags


def point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from each point p (n, 2) to the nearest of the segments a-b (m, 2), m."""
    out = np.full(len(p), np.inf)
    if len(a) == 0:
        return out
    # Bound the (chunk, m, 2) temporaries to ~2M pairs whatever the mesh size.
    chunk = max(1, 2_000_000 // len(a))
    ab = b - a
    ab2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    for s in range(0, len(p), chunk):
        q = p[s : s + chunk, None, :] - a[None, :, :]
        t = np.clip(np.einsum("ijk,jk->ij", q, ab) / ab2, 0.0, 1.0)
        d = q - t[..., None] * ab[None]
        out[s : s + chunk] = np.sqrt(np.min(np.einsum("ijk,ijk->ij", d, d), axis=1))
    return out


def _cross2(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    return u[..., 0] * v[..., 1] - u[..., 1] * v[..., 0]


def find_self_intersection(poly: np.ndarray, chunk: int = 512) -> tuple[int, int] | None:
    """Return a pair of non-adjacent edges of the closed polygon that cross, or None."""
    n = len(poly)
    a, b = poly, np.roll(poly, -1, axis=0)
    idx = np.arange(n)
    for s in range(0, n, chunk):
        i = idx[s : s + chunk, None]
        j = idx[None, :]
        p, r = a[i[:, 0]][:, None], (b - a)[i[:, 0]][:, None]
        q, u = a[None], (b - a)[None]
        den = _cross2(r, u)
        qp = q - p
        with np.errstate(divide="ignore", invalid="ignore"):
            t = _cross2(qp, u) / den
            w = _cross2(qp, r) / den
        adjacent = (np.abs(i - j) <= 1) | (np.abs(i - j) == n - 1)
        hit = (np.abs(den) > 1e-18) & (t > 1e-9) & (t < 1 - 1e-9) & (w > 1e-9) & (w < 1 - 1e-9)
        hit &= ~adjacent & (j > i)
        if hit.any():
            ii, jj = np.argwhere(hit)[0]
            return int(i[ii, 0]), int(jj)
    return None


@dataclasses.dataclass(frozen=True)
class FlatMesh:
    """A triangulated pattern.

    Attributes:
        points: (n, 2) m; the first ``n_boundary`` are the outline, counter-clockwise.
        triangles: (m, 3) int64, counter-clockwise (normal +z).
        n_boundary: number of outline vertices.
        edge_opening: opening tag per outline edge (i -> i + 1), length n_boundary.
    """

    points: np.ndarray
    triangles: np.ndarray
    n_boundary: int
    edge_opening: tuple[str | None, ...]

    @property
    def seam_vertex(self) -> np.ndarray:
        """(n_boundary,) bool: outline vertices shared by both layers (not inside an opening)."""
        tags = self.edge_opening
        nb = self.n_boundary
        return np.array([tags[i] is None or tags[i - 1] is None for i in range(nb)], dtype=bool)


def _hex_grid(poly: np.ndarray, h: float, rng: np.random.Generator) -> np.ndarray:
    """Jittered hex grid of spacing h covering the polygon, inside it and >= 0.6 h from it."""
    lo, hi = poly.min(axis=0), poly.max(axis=0)
    off = rng.uniform(0.0, h, size=2)
    ys = np.arange(lo[1] - h + off[1], hi[1] + h, h * _HEX_ROW)
    xs = np.arange(lo[0] - h + off[0], hi[0] + h, h)
    gx, gy = np.meshgrid(xs, ys)
    gx = gx + (np.arange(len(ys))[:, None] % 2) * 0.5 * h
    grid = np.stack([gx.ravel(), gy.ravel()], axis=1)
    # Jitter breaks the co-circular quadruples of a perfect lattice, which make Delaunay
    # ambiguous (and seed-independent flips would make meshes platform-dependent).
    grid = grid + rng.uniform(-0.12 * h, 0.12 * h, size=grid.shape)
    grid = grid[_MplPath(poly).contains_points(grid)]
    d = point_segment_distance(grid, poly, np.roll(poly, -1, axis=0))
    return grid[d >= 0.6 * h]


def _edge_keys(e: np.ndarray, n: int) -> np.ndarray:
    e = np.sort(e, axis=1)
    return e[:, 0].astype(np.int64) * n + e[:, 1]


def _conforming_delaunay(
    boundary: np.ndarray, tags: list[str | None], interior: np.ndarray, max_rounds: int = 12
):
    """Delaunay of boundary + interior, splitting boundary edges until all are reproduced."""
    boundary = boundary.copy()
    tags = list(tags)
    for _ in range(max_rounds):
        nb = len(boundary)
        pts = np.concatenate([boundary, interior], axis=0)
        dt = Delaunay(pts)
        simp = dt.simplices.astype(np.int64)
        n = len(pts)
        bedges = np.stack([np.arange(nb), (np.arange(nb) + 1) % nb], axis=1)
        have = np.isin(
            _edge_keys(bedges, n),
            _edge_keys(np.concatenate([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [2, 0]]]), n),
        )
        used = np.zeros(n, dtype=bool)
        used[simp.ravel()] = True
        if have.all() and used.all():
            return pts, nb, tags, dt
        # Split every missing edge at its midpoint; drop interior points inside the diametral
        # circles of the new halves, which is what stopped Delaunay from producing them.
        missing = set(np.flatnonzero(~have).tolist())
        new_b, new_t, mids, radii = [], [], [], []
        for i in range(nb):
            new_b.append(boundary[i])
            new_t.append(tags[i])
            if i in missing:
                m = 0.5 * (boundary[i] + boundary[(i + 1) % nb])
                new_b.append(m)
                new_t.append(tags[i])
                mids.append(m)
                radii.append(0.5 * np.linalg.norm(boundary[(i + 1) % nb] - boundary[i]))
        boundary, tags = np.array(new_b), new_t
        # Qhull skips points it considers coincident; they would only leave holes.
        interior = interior[used[nb:]]
        if len(interior) and mids:
            mids_a, radii_a = np.array(mids), np.array(radii)
            d = np.linalg.norm(interior[:, None, :] - mids_a[None], axis=2)
            interior = interior[~np.any(d < 1.5 * radii_a[None], axis=1)]
    raise RuntimeError("boundary could not be recovered by Delaunay refinement")


def _inside_triangles(dt: Delaunay, nb: int) -> np.ndarray:
    """Triangles inside the outline: flood fill from outline edges without crossing them."""
    simp = dt.simplices.astype(np.int64).copy()
    pts = dt.points
    nbr = dt.neighbors.astype(np.int64).copy()
    area2 = _cross2(pts[simp[:, 1]] - pts[simp[:, 0]], pts[simp[:, 2]] - pts[simp[:, 0]])
    flip = area2 < 0
    simp[flip] = simp[flip][:, [0, 2, 1]]
    nbr[flip] = nbr[flip][:, [0, 2, 1]]
    n = len(pts)
    bkeys = _edge_keys(np.stack([np.arange(nb), (np.arange(nb) + 1) % nb], axis=1), n)
    # Edge opposite vertex k of triangle t joins t to nbr[t, k].
    opp = [simp[:, [1, 2]], simp[:, [2, 0]], simp[:, [0, 1]]]
    rows, cols = [], []
    for k in range(3):
        ok = (nbr[:, k] >= 0) & ~np.isin(_edge_keys(opp[k], n), bkeys)
        rows.append(np.flatnonzero(ok))
        cols.append(nbr[ok, k])
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    m = len(simp)
    graph = sparse.coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(m, m))
    _, label = csgraph.connected_components(graph, directed=False)
    # A counter-clockwise triangle lies left of its directed edges, as does the interior of a
    # counter-clockwise outline: triangles holding directed outline edges are inside.
    directed = np.concatenate([simp[:, [0, 1]], simp[:, [1, 2]], simp[:, [2, 0]]])
    dkeys = directed[:, 0] * n + directed[:, 1]
    bdir = np.arange(nb) * n + (np.arange(nb) + 1) % nb
    seeds = np.flatnonzero(np.isin(dkeys, bdir)) % m
    inside = np.isin(label, np.unique(label[seeds]))
    tri = simp[inside]
    area2 = _cross2(pts[tri[:, 1]] - pts[tri[:, 0]], pts[tri[:, 2]] - pts[tri[:, 0]])
    return tri[area2 > 1e-14]


def _split_seam_chords(pts: np.ndarray, tri: np.ndarray, nb: int, seam: np.ndarray):
    """Split interior edges that join two seam vertices.

    Both layers share seam vertices, so such a chord would be used by two front and two back
    triangles (a non-manifold edge, and a zero-volume pocket between the layers).
    """
    pts = [p for p in pts]
    tri = tri.copy()
    n0 = len(pts)
    is_seam = np.zeros(n0, dtype=bool)
    is_seam[:nb] = seam
    bkeys = {(min(i, (i + 1) % nb), max(i, (i + 1) % nb)) for i in range(nb)}
    for _ in range(100000):
        e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
        ns = len(is_seam)
        both = is_seam[e[:, 0]] & is_seam[e[:, 1]]
        cand = [(int(a), int(b)) for a, b in e[both] if (min(a, b), max(a, b)) not in bkeys]
        if not cand:
            return np.array(pts), tri
        a, b = cand[0]
        m = ns
        pts.append(0.5 * (pts[a] + pts[b]))
        is_seam = np.append(is_seam, False)
        new = []
        keep = np.ones(len(tri), dtype=bool)
        for t_idx, t in enumerate(tri):
            ts = t.tolist()
            if a in ts and b in ts:
                keep[t_idx] = False
                # Rotate so the chord is (t0, t1) in this triangle's orientation.
                while not ({ts[0], ts[1]} == {a, b}):
                    ts = ts[1:] + ts[:1]
                u, v, w = ts
                new.extend([(u, m, w), (m, v, w)])
        tri = np.concatenate([tri[keep], np.array(new, dtype=np.int64)])
    raise RuntimeError("seam chord splitting did not terminate")


def _smooth(pts: np.ndarray, tri: np.ndarray, nb: int, iterations: int = 6) -> np.ndarray:
    """Laplacian smoothing of interior vertices, rejecting steps that degrade triangles."""
    n = len(pts)
    e = np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]])
    adj = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    adj = ((adj + adj.T) > 0).astype(np.float64)
    deg = np.asarray(adj.sum(axis=1)).ravel()
    movable = np.arange(n) >= nb

    def min_quality(p):
        a, b, c = p[tri[:, 0]], p[tri[:, 1]], p[tri[:, 2]]
        area2 = _cross2(b - a, c - a)
        l2 = np.sum((b - a) ** 2, 1) + np.sum((c - b) ** 2, 1) + np.sum((a - c) ** 2, 1)
        # 2*sqrt(3)*area/sum(l^2) is 1 for an equilateral triangle, 0 when flat.
        return np.sqrt(3.0) * area2 / np.maximum(l2, 1e-30)

    q_floor = min(0.15, float(min_quality(pts).min()))
    for _ in range(iterations):
        target = (adj @ pts) / np.maximum(deg, 1)[:, None]
        cand = pts.copy()
        cand[movable] = 0.5 * pts[movable] + 0.5 * target[movable]
        q = min_quality(cand)
        bad = q < q_floor
        if bad.any():
            revert = np.zeros(n, dtype=bool)
            revert[tri[bad].ravel()] = True
            cand[revert] = pts[revert]
            if (min_quality(cand) < q_floor).any():
                break
        pts = cand
    return pts


def mesh_outline(segments: list[Segment], h: float, rng: np.random.Generator) -> FlatMesh:
    """Triangulate a closed counter-clockwise outline at target edge length h (m).

    Raises ValueError when the outline crosses itself (invalid shape parameters) and
    RuntimeError when meshing fails (resolution too coarse for the smallest feature).
    """
    boundary, tags = resample_outline(segments, h)
    if signed_area(boundary) <= 0:
        raise ValueError("outline is not counter-clockwise (or has zero area)")
    hit = find_self_intersection(boundary)
    if hit is not None:
        raise ValueError(
            f"outline crosses itself near ({boundary[hit[0]][0]:.3f}, "
            f"{boundary[hit[0]][1]:.3f}) m at resolution {h:g} m"
        )
    interior = _hex_grid(boundary, h, rng)
    pts, nb, tags, dt = _conforming_delaunay(boundary, tags, interior)
    tri = _inside_triangles(dt, nb)
    seam = np.array([tags[i] is None or tags[i - 1] is None for i in range(nb)], dtype=bool)
    pts, tri = _split_seam_chords(pts, tri, nb, seam)
    used = np.zeros(len(pts), dtype=bool)
    used[tri.ravel()] = True
    if not used[:nb].all():
        raise RuntimeError("outline vertex left out of the triangulation")
    # Interior points never reached by the flood fill cannot exist (they lie inside), but
    # compact anyway so indices stay dense.
    remap = np.cumsum(used) - 1
    pts, tri = pts[used], remap[tri]
    pts = _smooth(pts, tri, nb)
    return FlatMesh(pts, tri.astype(np.int64), nb, tuple(tags))
