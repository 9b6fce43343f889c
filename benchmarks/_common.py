"""Shared helpers of the benchmarks (not a benchmark)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from taichi_garment.diagnostics import mesh_edges
from taichi_garment.geometry.sheet import grid_cloth

__all__ = ["grid_cloth", "stack_metrics"]


def stack_metrics(sheets: list[np.ndarray], xy_radius: float) -> tuple[float, bool]:
    """(smallest distance m between particles of different sheets, layers preserved).

    ``sheets`` are final positions, listed bottom to top as initially stacked. Layers are
    preserved when, wherever sheet b lies over sheet a < b in x-y (within ``xy_radius``),
    every such particle of b is above the particles of a beneath it.
    """
    min_gap = np.inf
    preserved = True
    for a in range(len(sheets)):
        tree3 = cKDTree(sheets[a])
        tree2 = cKDTree(sheets[a][:, :2])
        for b in range(a + 1, len(sheets)):
            d, _ = tree3.query(sheets[b])
            min_gap = min(min_gap, float(d.min()))
            for k, nbrs in enumerate(tree2.query_ball_point(sheets[b][:, :2], xy_radius)):
                if nbrs and sheets[b][k, 2] <= sheets[a][nbrs, 2].max():
                    preserved = False
                    break
    return min_gap, preserved


def max_edge_stretch(sheets: list[np.ndarray], triangles: np.ndarray, rest: np.ndarray) -> float:
    """Largest relative edge elongation (length / rest length - 1) over ``sheets``.

    Every sheet is a copy of the mesh ``triangles`` (F,3) with rest vertices ``rest`` (V,3) m;
    0.1 means some edge is 10 % longer than at rest (how stiff the cloth behaved).
    """
    e = mesh_edges(triangles)
    l0 = np.linalg.norm(rest[e[:, 0]] - rest[e[:, 1]], axis=1)
    worst = 0.0
    for x in sheets:
        length = np.linalg.norm(x[e[:, 0]] - x[e[:, 1]], axis=1)
        worst = max(worst, float(np.max(length / l0 - 1.0)))
    return worst
