"""The cloth solver: ``step(state_in, state_out, control, dt)``.

Scheme: XPBD with small steps (Macklin et al. 2019). Each frame of ``dt`` s is split into
``substeps``; each substep predicts positions under gravity, projects the spring
constraints colour by colour (Gauss-Seidel) interleaved with averaged Jacobi cloth-cloth
contact for ``iterations`` rounds, pushes particles out of the SDF colliders with Coulomb
friction, derives velocities from the position change and damps relative motion along
springs. Many small substeps with few iterations converge stiff cloth faster than few
substeps with many iterations, at the same cost.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import taichi as ti

from taichi_garment import kernels
from taichi_garment.model import MAX_GRIPPERS, Control, Model, State


class SimulationDiverged(RuntimeError):
    """The simulation produced NaN/inf or a particle faster than the configured limit."""

    def __init__(self, garment: int, name: str, step: int, detail: str):
        super().__init__(f"simulation diverged at step {step}: garment {garment} ({name}) {detail}")
        self.garment = garment
        self.garment_name = name
        self.step = step


@dataclasses.dataclass(frozen=True)
class SolverConfig:
    """Solver settings.

    Attributes:
        substeps: substeps per ``step`` call (frame).
        iterations: constraint iterations per substep.
        cloth_contact: cloth-cloth and self contact on/off (collider contact is always on).
        contact_margin: m, extra reach of the neighbour lists; they are rebuilt once per
            frame and whenever particles have moved relative to each other by more.
        contact_relaxation: over-relaxation of the averaged Jacobi contact pass.
        max_speed: m/s; a faster particle raises :class:`SimulationDiverged`.
        check_divergence: measure NaN and speed after every frame (one small readback).
    """

    substeps: int = 10
    iterations: int = 2
    cloth_contact: bool = True
    contact_margin: float = 0.006
    contact_relaxation: float = 1.0
    max_speed: float = 40.0
    check_divergence: bool = True

    def __post_init__(self):
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 200):
            raise ValueError("substeps must be an int in [1, 200]")
        if not (isinstance(self.iterations, int) and 1 <= self.iterations <= 50):
            raise ValueError("iterations must be an int in [1, 50]")
        if not 0 < self.contact_margin < 0.1:
            raise ValueError("contact_margin must be in (0, 0.1) m")
        if not 0 < self.contact_relaxation <= 2:
            raise ValueError("contact_relaxation must be in (0, 2]")
        if self.max_speed <= 0:
            raise ValueError("max_speed must be > 0 m/s")


@dataclasses.dataclass(frozen=True)
class Snapshot:
    """Complete, picklable simulation state: restore + the same steps = the same result."""

    positions: np.ndarray  # (N,3) float32 m
    velocities: np.ndarray  # (N,3) float32 m/s
    control: dict
    step_count: int


class Solver:
    """Advances a :class:`State` of one :class:`Model`; holds only scratch buffers."""

    def __init__(self, model: Model, config: SolverConfig | None = None):
        model.check()
        self.model = model
        self.config = config or SolverConfig()
        n = model.num_particles
        self.step_count = 0
        self._x_prev = ti.ndarray(ti.math.vec3, shape=n)
        self._x_build = ti.ndarray(ti.math.vec3, shape=n)
        self._w = ti.ndarray(ti.f32, shape=n)
        self._dx = ti.ndarray(ti.math.vec3, shape=n)
        self._lam = ti.ndarray(ti.f32, shape=max(model.num_springs, 1))
        buckets = 1 << max(10, int(math.ceil(math.log2(2 * n))))
        self._bucket_of = ti.ndarray(ti.i32, shape=n)
        self._bucket_start = ti.ndarray(ti.i32, shape=buckets + 1)
        self._bucket_cursor = ti.ndarray(ti.i32, shape=buckets)
        self._bucket_items = ti.ndarray(ti.i32, shape=n)
        self._bucket_points = ti.ndarray(ti.math.vec4, shape=n)
        self._nbr = ti.ndarray(ti.i32, shape=(n, kernels.NEIGHBOR_CAPACITY))
        self._nbr_count = ti.ndarray(ti.i32, shape=n)
        self._overflow = ti.ndarray(ti.i32, shape=1)
        self._spread = ti.ndarray(
            ti.math.vec3, shape=(2, (n + kernels.SPREAD_BLOCK - 1) // kernels.SPREAD_BLOCK)
        )
        self._measure = ti.ndarray(ti.f32, shape=(model.num_garments, 2))
        self._cell = 2.0 * model.max_contact_radius + self.config.contact_margin
        self.neighbor_builds = 0
        self._built_for = None
        self._num_colors = model.num_colors
        self._nbr_count.fill(0)

    # ------------------------------------------------------------------------------------
    def step(self, state_in: State, state_out: State, control: Control, dt: float) -> None:
        """Advance ``state_in`` by ``dt`` seconds into ``state_out`` (may be the same)."""
        model = self.model
        model.check()
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"dt must be a positive number of seconds, got {dt}")
        if state_out is not state_in:
            state_out.assign(state_in)
        cfg = self.config
        control.sync()
        control.handle_d.from_numpy(control.advance(dt))
        x, v = state_out.x, state_out.v
        h = dt / cfg.substeps
        gravity = ti.math.vec3(*model.gravity)
        colliders = model.colliders
        # Lists stay valid while no two particles can have closed in by more than the margin;
        # a restore, another state or a change of enabled garments invalidates them. Valid
        # lists hold every contact, sorted, so a replay from a snapshot sums the same terms
        # in the same order and is bit-identical however the lists were built.
        key = (id(state_out), id(control), control.enabled_version)
        for sub in range(cfg.substeps):
            if cfg.cloth_contact and (
                self._built_for != key
                or kernels.displacement_spread(x, self._x_build, control.enabled_d, self._spread)
                > cfg.contact_margin
            ):
                self._build_neighbors(x, control)
                self._built_for = key
            kernels.substep(
                self._num_colors, cfg.iterations, cfg.cloth_contact, x, v, self._x_prev,
                self._w, self._dx, self._lam, model.inv_mass_d, control.enabled_d,
                control.attach_d, control.attach_offset_d, control.handle_d,
                model.spring_pairs_d, model.spring_params_d, model.color_offsets_d,
                model.radius_d, model.friction_d, self._nbr, self._nbr_count,
                model.thickness_d, *colliders.args, colliders.num_colliders,
                (sub + 1) / cfg.substeps, gravity, h, cfg.contact_relaxation,
            )  # fmt: skip
        self.step_count += 1
        if cfg.check_divergence:
            self._check_divergence(state_out, control)

    def _build_neighbors(self, x, control: Control) -> None:
        m = self.model
        kernels.build_neighbors(
            x, m.rest_d, m.radius_d, m.garment_d, control.enabled_d, m.excl_offsets_d,
            m.excl_indices_d, self._bucket_of, self._bucket_start, self._bucket_cursor,
            self._bucket_items, self._bucket_points, self._nbr, self._nbr_count,
            self._overflow, 1.0 / self._cell, self.config.contact_margin,
        )  # fmt: skip
        self._x_build.copy_from(x)
        self.neighbor_builds += 1

    def _check_divergence(self, state: State, control: Control) -> None:
        kernels.measure_particles(
            state.x, state.v, self.model.garment_d, control.enabled_d, self._measure
        )
        stats = self._measure.to_numpy()
        for g in range(self.model.num_garments):
            speed, bad = stats[g]
            name = self.model.garment_names[g]
            if bad > 0:
                raise SimulationDiverged(g, name, self.step_count, f"has {int(bad)} NaN/inf values")
            if speed > self.config.max_speed:
                raise SimulationDiverged(
                    g, name, self.step_count,
                    f"moves at {speed:.1f} m/s > max_speed {self.config.max_speed} m/s",
                )  # fmt: skip

    def neighbor_overflow(self) -> int:
        """Candidates dropped at the last neighbour build (lists are capped)."""
        return int(self._overflow.to_numpy()[0])

    def max_speeds(self, state: State, control: Control) -> np.ndarray:
        """(G,) max particle speed per garment, m/s."""
        kernels.measure_particles(
            state.x, state.v, self.model.garment_d, control.enabled_d, self._measure
        )
        return self._measure.to_numpy()[:, 0].copy()

    # ------------------------------------------------------------------------------------
    def snapshot(self, state: State, control: Control) -> Snapshot:
        """Copy out everything that determines the future of ``state`` under ``control``."""
        return Snapshot(state.positions(), state.velocities(), control.snapshot(), self.step_count)

    def restore(self, snap: Snapshot, state: State, control: Control) -> None:
        state.set_positions(snap.positions)
        state.set_velocities(snap.velocities)
        control.restore(snap.control)
        self.step_count = snap.step_count
        self._built_for = None


__all__ = ["MAX_GRIPPERS", "SimulationDiverged", "Snapshot", "Solver", "SolverConfig"]
