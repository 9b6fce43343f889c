"""A flat square cloth sheet, the test and benchmark workhorse of the solver."""

from __future__ import annotations

import numpy as np

_PLANE_AXES = ("xy", "xz")


def grid_cloth(
    n: int, size: float, *, origin=(0.0, 0.0, 0.0), plane: str = "xy"
) -> tuple[np.ndarray, np.ndarray]:
    """A square n x n particle sheet of side ``size`` m.

    Vertex (i, j) has index ``i * n + j`` and sits at ``origin`` plus ``i * size / (n - 1)``
    along the first axis of ``plane`` ("xy": +x then +y; "xz": +x then -z, a hanging
    sheet). Each grid square is split along its (i, j)-(i+1, j+1) diagonal.

    Returns:
        vertices (n*n, 3) float64 m and triangles (2 (n-1)^2, 3) int64.
    """
    if plane not in _PLANE_AXES:
        raise ValueError(f"plane must be one of {', '.join(_PLANE_AXES)}, got {plane!r}")
    s = np.linspace(0.0, size, n)
    a, b = np.meshgrid(s, s, indexing="ij")
    zeros = np.zeros(n * n)
    axes = {"xy": (a.ravel(), b.ravel(), zeros), "xz": (a.ravel(), zeros, -b.ravel())}[plane]
    v = np.stack(axes, axis=1) + np.asarray(origin, dtype=np.float64)
    idx = np.arange(n * n).reshape(n, n)
    q00, q10 = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel()
    q11, q01 = idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([q00, q10, q11], 1), np.stack([q00, q11, q01], 1)])
    return v, f


__all__ = ["grid_cloth"]
