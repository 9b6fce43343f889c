"""taichi-garment: cluttered-garment simulation in Taichi.

Import never initialises Taichi; call :func:`init` (``arch="auto"`` picks a GPU when one
is found, else the CPU) before building a Model::

    import taichi_garment as tg
    tg.init("cpu")
    builder = tg.ModelBuilder()
    builder.add_cloth(vertices, triangles, tg.ClothMaterial())
    builder.add_collider(tg.colliders.Collider(tg.colliders.Plane((0, 0, 1), 0.0)))
    model = builder.finalize()
    state, control = model.state(), model.control()
    solver = tg.Solver(model)
    solver.step(state, state, control, 1 / 60)
"""

import os as _os

# Taichi prints a banner to stdout when imported; the CLIs here print tables and JSON there.
# ENABLE_TAICHI_HEADER_PRINT=1 brings it back.
_os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")

from taichi_garment import colliders  # noqa: E402
from taichi_garment.builder import ClothMaterial, ModelBuilder, ModelData, SpringKind
from taichi_garment.model import Control, Gripper, Model, State
from taichi_garment.runtime import (
    Arch,
    NotInitializedError,
    current_arch,
    ensure_init,
    init,
    is_initialized,
)
from taichi_garment.solver import (
    SimulationDiverged,
    Snapshot,
    Solver,
    SolverConfig,
    SpringSchedule,
)

__all__ = [
    "Arch",
    "ClothMaterial",
    "Control",
    "Gripper",
    "Model",
    "ModelBuilder",
    "ModelData",
    "NotInitializedError",
    "SimulationDiverged",
    "Snapshot",
    "Solver",
    "SolverConfig",
    "SpringKind",
    "SpringSchedule",
    "State",
    "colliders",
    "current_arch",
    "ensure_init",
    "init",
    "is_initialized",
]
__version__ = "0.1.0"
