"""Grasps: rigid and compliant (Control.grasp(stiffness=...)), and releases over time."""

import numpy as np
import pytest
from physics_helpers import grid_cloth, run

import taichi_garment as tg
from taichi_garment.colliders import Collider, Plane


def _sheet_on_floor():
    b = tg.ModelBuilder()
    v, f = grid_cloth(12, 0.3, origin=(-0.15, -0.15, 0.004))
    b.add_cloth(v, f)
    b.add_collider(Collider(Plane(normal=(0, 0, 1), offset=0.0), friction=0.6))
    model = b.finalize()
    state, control = model.state(), model.control()
    solver = tg.Solver(model)
    run(solver, state, control, 5)
    return model, state, control, solver


def _press_and_release(stiffness):
    """Grasp the sheet's middle, push the handle 3 cm into the floor, hold, let go: the
    highest particle (m) over the 0.4 s after the release."""
    model, state, control, solver = _sheet_on_floor()
    g = control.add_gripper(speed=0.3)
    control.grasp(g, state, (0.0, 0.0, 0.004), radius=0.04, stiffness=stiffness)
    control.move_to(g, (0.0, 0.0, -0.03))
    run(solver, state, control, 15)
    control.release(g, duration=0.1)
    top = 0.0
    for _ in range(24):
        run(solver, state, control, 1)
        top = max(top, float(state.positions()[:, 2].max()))
    assert control.held_particles(g).size == 0  # the release ran its course
    return top


def test_a_compliant_grasp_yields_where_a_rigid_one_stores_a_throw(ti_cpu):
    # A rigid grasp pressed into the floor bends the sheet around it (its particles go
    # where the handle goes); let go, the sheet flies. A compliant one stops at the floor.
    assert _press_and_release(None) > 0.2
    assert _press_and_release(300.0) < 0.05


def test_a_compliant_grasp_carries_a_sheet_close_to_its_handle(ti_cpu):
    model, state, control, solver = _sheet_on_floor()
    g = control.add_gripper(speed=0.3)
    held = control.grasp(g, state, (0.0, 0.0, 0.004), radius=0.04, stiffness=300.0)
    offsets = control.attach_offset[held].astype(np.float64)
    control.move_to(g, (0.0, 0.0, 0.3))
    run(solver, state, control, 75)  # 1 s at 0.3 m/s, then 0.25 s still
    lag = np.linalg.norm(state.positions()[held] - (g.position + offsets), axis=1)
    # 12x12 sheet of 0.2 kg/m^2: 18 g on 300 N/m sags 0.6 mm; the rest is the pull's lag
    assert lag.max() < 0.01
    assert state.positions()[:, 2].min() > 0.05  # lifted clear of the floor


def test_grasp_and_release_settings_are_checked(ti_cpu):
    model, state, control, solver = _sheet_on_floor()
    g = control.add_gripper()
    for bad in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError):
            control.grasp(g, state, (0.0, 0.0, 0.004), radius=0.04, stiffness=bad)
    control.grasp(g, state, (0.0, 0.0, 0.004), radius=0.04, stiffness=100.0)
    for bad in (-0.1, float("nan")):
        with pytest.raises(ValueError):
            control.release(g, duration=bad)
