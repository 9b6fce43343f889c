"""Exact checks of a cloth configuration: does any mesh edge pass through a triangle?

The crossing count is the test that contact must pass: a pile whose garments went
through each other (or through themselves) shows mesh edges piercing triangles that do
not share a vertex with them. The test is exact up to float64 rounding of float32 input:
an edge PQ crosses triangle ABC when P and Q lie strictly on opposite sides of ABC's
plane and the line PQ passes strictly inside ABC (three orientations of one sign).
Touching (any orientation exactly 0) does not count.

Numpy and scipy only; no Taichi.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from scipy.spatial import cKDTree

# Candidate (edge, triangle) pairs are tested in chunks of this many (memory, not result).
_PAIR_CHUNK = 1 << 20


@dataclasses.dataclass(frozen=True)
class Crossings:
    """Edges passing through triangles they do not share a vertex with.

    Attributes:
        edges: (C,2) int64 particle indices of the crossing edges (each edge once).
        triangles: (C,) int64 index of one triangle each edge passes through: the lowest
            index among another garment's, if it crosses one, else among its own.
        between_garments: how many of the C edges cross a triangle of another garment.
    """

    edges: np.ndarray
    triangles: np.ndarray
    between_garments: int

    @property
    def count(self) -> int:
        """C, the number of crossing edges."""
        return int(self.edges.shape[0])

    @property
    def self_crossings(self) -> int:
        """Crossing edges that pass through their own garment."""
        return self.count - self.between_garments


def mesh_edges(triangles: np.ndarray) -> np.ndarray:
    """(E,2) int64 unique undirected edges (low index first) of (F,3) triangles."""
    t = np.asarray(triangles, dtype=np.int64)
    e = np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]])
    return np.unique(np.sort(e, axis=1), axis=0)


def _orient(a, b, c, d):
    """Sign-carrying volume of (a, b, c, d), (K,) float64: det[b-a, c-a, d-a]."""
    u, v, w = b - a, c - a, d - a
    return np.einsum("ij,ij->i", u, np.cross(v, w))


def _pierces(p, q, a, b, c) -> np.ndarray:
    """(K,) bool: segment pq passes strictly through triangle abc."""
    sp = _orient(a, b, c, p)
    sq = _orient(a, b, c, q)
    opposite = sp * sq < 0.0
    o1 = _orient(p, q, a, b)
    o2 = _orient(p, q, b, c)
    o3 = _orient(p, q, c, a)
    inside = ((o1 > 0) & (o2 > 0) & (o3 > 0)) | ((o1 < 0) & (o2 < 0) & (o3 < 0))
    return opposite & inside


def _candidate_pairs(mid, half, edge_group, centroid, tri_r, tri_group):
    """(edge, triangle) index pairs with |mid_e - centroid_t| <= half_e + tri_r_t bound
    by group (garment): each pair of groups is searched with its own largest reach, so a
    fine garment is not searched as far as the coarsest one's triangles need."""
    found_e, found_t = [], []
    edge_groups = [np.flatnonzero(edge_group == g) for g in np.unique(edge_group)]
    tri_groups = [np.flatnonzero(tri_group == g) for g in np.unique(tri_group)]
    tri_trees = [(t, cKDTree(centroid[t]), float(tri_r[t].max())) for t in tri_groups]
    for e in edge_groups:
        tree = cKDTree(mid[e])
        for t, tri_tree, r in tri_trees:
            reach = (float(half[e].max()) + r) * (1 + 1e-9)
            pairs = tree.sparse_distance_matrix(tri_tree, reach, output_type="ndarray")
            found_e.append(e[pairs["i"]])
            found_t.append(t[pairs["j"]])
    if not found_e:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(found_e), np.concatenate(found_t)


def count_crossings(
    positions: np.ndarray,
    triangles: np.ndarray,
    particle_garment: np.ndarray | None = None,
    *,
    enabled: np.ndarray | None = None,
) -> Crossings:
    """Every mesh edge that passes through a triangle it shares no vertex with.

    Args:
        positions: (N,3) particle positions, m.
        triangles: (F,3) particle indices (all garments of a Model: ``model.triangles``).
        particle_garment: (N,) garment index of each particle (for ``between_garments``);
            default: every particle in garment 0.
        enabled: (N,) bool, particles taking part (a retrieved garment is frozen out);
            default all. A triangle or edge with a disabled particle is skipped.
    """
    x = np.asarray(positions, dtype=np.float64)
    tris = np.asarray(triangles, dtype=np.int64)
    n = x.shape[0]
    garment = (
        np.zeros(n, dtype=np.int64) if particle_garment is None else np.asarray(particle_garment)
    )
    if enabled is not None:
        on = np.asarray(enabled, dtype=bool)
        tris = tris[on[tris].all(axis=1)]
    edges = mesh_edges(tris)
    empty = Crossings(np.zeros((0, 2), np.int64), np.zeros(0, np.int64), 0)
    if tris.shape[0] == 0 or edges.shape[0] == 0 or not np.all(np.isfinite(x)):
        return empty
    # Candidates: an edge can pierce a triangle only if its midpoint lies within half its
    # length plus the triangle's circumscribing radius (about its centroid) of the centroid.
    tri_pts = x[tris]
    centroid = tri_pts.mean(axis=1)
    tri_r = np.linalg.norm(tri_pts - centroid[:, None], axis=2).max(axis=1)
    mid = 0.5 * (x[edges[:, 0]] + x[edges[:, 1]])
    half = 0.5 * np.linalg.norm(x[edges[:, 0]] - x[edges[:, 1]], axis=1)
    ei, ti_ = _candidate_pairs(mid, half, garment[edges[:, 0]], centroid, tri_r,
                               garment[tris[:, 0]])
    if ei.size == 0:
        return empty
    hit_e, hit_t = [], []
    for s in range(0, ei.shape[0], _PAIR_CHUNK):
        e, t = ei[s : s + _PAIR_CHUNK], ti_[s : s + _PAIR_CHUNK]
        keep = np.linalg.norm(mid[e] - centroid[t], axis=1) <= half[e] + tri_r[t]
        tv = tris[t]
        ev = edges[e]
        shares = (tv[:, :, None] == ev[:, None, :]).any(axis=(1, 2))
        keep &= ~shares
        e, t, tv, ev = e[keep], t[keep], tv[keep], ev[keep]
        hit = _pierces(x[ev[:, 0]], x[ev[:, 1]], x[tv[:, 0]], x[tv[:, 1]], x[tv[:, 2]])
        hit_e.append(e[hit])
        hit_t.append(t[hit])
    e = np.concatenate(hit_e)
    t = np.concatenate(hit_t)
    if e.size == 0:
        return empty
    # Per edge, the lowest-index triangle it crosses, one of another garment if any: the
    # same answer whatever order the candidates came in.
    other = garment[edges[e, 0]] != garment[tris[t, 0]]
    order = np.lexsort((t, ~other, e))
    e, t, other = e[order], t[order], other[order]
    e, first = np.unique(e, return_index=True)
    return Crossings(edges[e], t[first], int(other[first].sum()))


def model_crossings(model, positions: np.ndarray, garment_enabled=None) -> Crossings:
    """:func:`count_crossings` of a Model's garments at ``positions`` (N,3) m; only the
    garments with ``garment_enabled[g]`` (default all)."""
    data = model.data
    enabled = None
    if garment_enabled is not None:
        enabled = np.asarray(garment_enabled, dtype=bool)[data.particle_garment]
    return count_crossings(positions, data.triangles, data.particle_garment, enabled=enabled)


__all__ = ["Crossings", "count_crossings", "mesh_edges", "model_crossings"]
