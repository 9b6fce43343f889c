"""Small scene builders shared by the physics tests (not a test module)."""

import numpy as np


def grid_cloth(n: int, size: float, *, origin=(0.0, 0.0, 0.0), plane: str = "xy"):
    """A square n x n particle sheet of side ``size`` m: vertices (n*n,3), triangles.

    Vertex (i, j) has index i * n + j; i runs along the first axis of ``plane``.
    """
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


def run(solver, state, control, frames: int, dt: float = 1.0 / 60.0):
    """Step ``frames`` frames in place; returns the state."""
    for _ in range(frames):
        solver.step(state, state, control, dt)
    return state
