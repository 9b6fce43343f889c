"""Small scene builders shared by the physics tests (not a test module)."""

from taichi_garment.geometry.sheet import grid_cloth

__all__ = ["grid_cloth", "run"]


def run(solver, state, control, frames: int, dt: float = 1.0 / 60.0):
    """Step ``frames`` frames in place; returns the state."""
    for _ in range(frames):
        solver.step(state, state, control, dt)
    return state
