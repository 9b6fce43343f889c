"""Shared helpers of the benchmarks (not a benchmark)."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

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
