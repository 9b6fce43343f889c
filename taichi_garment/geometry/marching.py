"""Marching tetrahedra: the zero level set of a sampled field as a closed, outward mesh."""

from __future__ import annotations

import numpy as np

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


__all__ = ["marching_tetrahedra"]
