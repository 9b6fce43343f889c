"""Model (static data on the device), State (positions, velocities) and Control (inputs).

Everything Taichi-side is a ``ti.ndarray``: unlike fields, ndarrays can be allocated at
any time, so several Models live in one process (one per candidate scene, say).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import numpy as np
import taichi as ti

from taichi_garment import runtime
from taichi_garment.builder import ModelData
from taichi_garment.validation import as_positive

MAX_GRIPPERS = 8


def _ndarray(values: np.ndarray, dtype, vec: int | None = None):
    """Upload ``values`` into a new ndarray (at least one element, so empty sets work)."""
    values = np.asarray(values)
    n = max(int(values.shape[0]), 1)
    if vec is None:
        arr = ti.ndarray(dtype, shape=n)
        host = np.zeros(n, dtype=_NP[dtype])
    else:
        arr = ti.ndarray(ti.types.vector(vec, dtype), shape=n)
        host = np.zeros((n, vec), dtype=_NP[dtype])
    host[: values.shape[0]] = values
    arr.from_numpy(host)
    return arr


_NP = {ti.f32: np.float32, ti.i32: np.int32}


class Model:
    """Static simulation data uploaded from a :class:`~taichi_garment.builder.ModelData`.

    Host copies stay available as ``model.data`` (numpy). Attributes ending in ``_d`` are
    device ndarrays used by the kernels.
    """

    def __init__(self, data: ModelData):
        from taichi_garment.colliders import ColliderSet

        self.generation = runtime.require_init()
        self.data = data
        n = data.num_particles
        inv_mass = np.where(data.masses > 0, 1.0 / np.maximum(data.masses, 1e-30), 0.0)
        self.inv_mass_d = _ndarray(inv_mass, ti.f32)
        self.rest_d = _ndarray(data.rest_positions, ti.f32, 3)
        self.garment_d = _ndarray(data.particle_garment, ti.i32)
        self.radius_d = _ndarray(data.contact_radius, ti.f32)
        self.thickness_d = _ndarray(data.collider_thickness, ti.f32)
        self.friction_d = _ndarray(data.particle_friction, ti.f32, 2)
        self.spring_pairs_d = _ndarray(data.spring_pairs, ti.i32, 2)
        self.spring_params_d = _ndarray(
            np.stack(
                [data.spring_rest_length, data.spring_compliance, data.spring_damping], axis=1
            ),
            ti.f32,
            3,
        )
        # Kernels unroll the colour loop at compile time; padding the colour count to a
        # multiple of 8 (empty colours cost a few microseconds) keeps compiled variants few.
        self.num_colors = -(-data.num_colors // 8) * 8
        offsets = data.spring_color_offsets
        padded = np.concatenate([offsets, np.full(self.num_colors - data.num_colors, offsets[-1])])
        self.color_offsets_d = _ndarray(padded, ti.i32)
        self.excl_offsets_d = _ndarray(data.contact_exclusion_offsets, ti.i32)
        self.excl_indices_d = _ndarray(data.contact_exclusion_indices, ti.i32)
        self.colliders = ColliderSet.from_colliders(list(data.colliders)).upload()
        self.num_particles = n
        self.num_garments = data.num_garments
        self.num_springs = data.num_springs
        self.gravity = tuple(float(g) for g in data.gravity)
        self.max_contact_radius = float(data.contact_radius.max())
        # The springs as a graph (rest lengths m) for the long-range attachments: with the
        # shear and bend springs beside the edges, path lengths follow the rest surface
        # much closer than edge paths alone (which zig-zag: up to ~8% longer on a grid).
        from scipy.sparse import coo_matrix

        pairs = data.spring_pairs.astype(np.int64)
        self.spring_graph = coo_matrix(
            (data.spring_rest_length.astype(np.float64), (pairs[:, 0], pairs[:, 1])),
            shape=(n, n),
        ).tocsr()
        """Spring rest lengths [m] as a sparse (N, N) matrix."""

    # Convenience views of the host data -------------------------------------------------
    @property
    def particle_offsets(self) -> np.ndarray:
        """(G+1,) int: garment g owns particles ``[o[g], o[g+1])``."""
        return self.data.particle_offsets

    @property
    def garment_names(self) -> tuple[str, ...]:
        return self.data.garment_names

    @property
    def triangles(self) -> np.ndarray:
        """(F,3) int32 global particle indices."""
        return self.data.triangles

    def garment_slice(self, g: int) -> slice:
        o = self.data.particle_offsets
        return slice(int(o[g]), int(o[g + 1]))

    def state(self, positions=None) -> State:
        """A new State at ``positions`` (N,3) m (default: the builder's vertices), at rest."""
        return State(self, self.data.rest_positions if positions is None else positions)

    def control(self) -> Control:
        return Control(self)

    def check(self) -> None:
        runtime.check_generation(self.generation, "Model")


class State:
    """Particle positions (N,3) m and velocities (N,3) m/s on the device."""

    def __init__(self, model: Model, positions):
        self.model = model
        n = model.num_particles
        self.x = ti.ndarray(ti.math.vec3, shape=n)
        """3D positions of particles [m], shape (particle_count,)"""
        self.v = ti.ndarray(ti.math.vec3, shape=n)
        """3D velocities of particles [m/s], shape (particle_count,)"""
        self.version = 0
        """Counts the writes from the host (set_positions, set_velocities, assign): a
        Solver's caches of this State hold while it is unchanged."""
        self.set_positions(positions)
        self.set_velocities(np.zeros((n, 3)))

    def positions(self) -> np.ndarray:
        """(N,3) float32 copy, m."""
        return self.x.to_numpy()

    def velocities(self) -> np.ndarray:
        """(N,3) float32 copy, m/s."""
        return self.v.to_numpy()

    def set_positions(self, positions) -> None:
        self.x.from_numpy(self._checked(positions, "positions"))
        self.version += 1

    def set_velocities(self, velocities) -> None:
        self.v.from_numpy(self._checked(velocities, "velocities"))
        self.version += 1

    def assign(self, other: State) -> None:
        """Copy another State of the same model into this one."""
        self.x.copy_from(other.x)
        self.v.copy_from(other.v)
        self.version += 1

    def _checked(self, a, what: str) -> np.ndarray:
        a = np.asarray(a, dtype=np.float32)
        if a.shape != (self.model.num_particles, 3):
            raise ValueError(f"{what} must be ({self.model.num_particles}, 3), got {a.shape}")
        return np.ascontiguousarray(a)


@dataclasses.dataclass
class Gripper:
    """A kinematic handle that carries the particles it grasped (rigid translation), or,
    with a grasp stiffness, pulls them along by springs.

    The handle moves through its waypoints at ``speed`` m/s; attached particles keep (or
    are pulled towards) their offset from the handle. Use through :class:`Control`.
    """

    index: int
    position: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    waypoints: list = dataclasses.field(default_factory=list)
    speed: float = 0.3
    active: bool = False
    stiffness: float | None = None
    """Stiffness [N/m] of the grasp in progress, shared by its particles (each tied to its
    handle point by stiffness / held particles); None: rigid (``Control.grasp``)."""
    held_count: int = 0
    """Particles the grasp in progress holds."""
    release_time: float = 0.0
    """Length [s] of the release in progress (``Control.release(duration=...)``); 0: none."""
    release_elapsed: float = 0.0
    """Time [s] of the release in progress that has passed."""

    def grip(self) -> float:
        """Stiffness [N/m] tying each grasped particle to its handle point now, falling
        linearly to 0 over a release; -1 for a rigid grasp (see ``kernels._grip``)."""
        if self.stiffness is None:
            return -1.0
        per_particle = self.stiffness / max(self.held_count, 1)
        if self.release_time <= 0.0:
            return per_particle
        return per_particle * max(0.0, 1.0 - self.release_elapsed / self.release_time)

    @property
    def moving(self) -> bool:
        return bool(self.waypoints)


class Control:
    """Inputs to the solver: grippers, and which garments take part in the simulation.

    Host-side numpy arrays are the truth; the device copies are refreshed by the solver
    when they change, so snapshots are plain numpy.
    """

    def __init__(self, model: Model):
        self.model = model
        n = model.num_particles
        self.attach = np.full(n, -1, dtype=np.int32)
        self.attach_offset = np.zeros((n, 3), dtype=np.float32)
        self.garment_enabled = np.ones(model.num_garments, dtype=bool)
        self.grippers: list[Gripper] = []
        self.enabled_version = 0
        self.tether = np.full(n, -1, dtype=np.int32)
        self.tether_length = np.zeros(n, dtype=np.float32)
        # Particle positions [m] at the last grasp, shape (particle_count, 3), or None: a
        # tether is never shorter than its particle's distance to its anchor then.
        self.grasp_positions: np.ndarray | None = None
        self.attach_d = ti.ndarray(ti.i32, shape=n)
        self.attach_offset_d = ti.ndarray(ti.math.vec3, shape=n)
        # Long-range attachments: anchor (a grasped particle, -1: none) and rest geodesic
        # distance to it [m] per particle; no_tether_d: all -1 (attachments off).
        self.tether_d = ti.ndarray(ti.i32, shape=n)
        self.tether_length_d = ti.ndarray(ti.f32, shape=n)
        self.no_tether_d = ti.ndarray(ti.i32, shape=n)
        self.no_tether_d.fill(-1)
        self.enabled_d = ti.ndarray(ti.i32, shape=n)
        # Each gripper's handle position [m] and grip (Gripper.grip, N/m) at the frame's
        # start and end, shape (2, MAX_GRIPPERS) vec4.
        self.handle_d = ti.ndarray(ti.math.vec4, shape=(2, MAX_GRIPPERS))
        self._dirty = True

    # Garments ---------------------------------------------------------------------------
    def set_garment_enabled(self, garment: int, enabled: bool) -> None:
        """Freeze a garment out of the simulation (no motion, no contact) or bring it back."""
        self.garment_enabled[garment] = bool(enabled)
        self.enabled_version += 1
        self._dirty = True

    # Grippers ---------------------------------------------------------------------------
    def add_gripper(self, position=(0.0, 0.0, 0.0), speed: float = 0.3) -> Gripper:
        if len(self.grippers) >= MAX_GRIPPERS:
            raise ValueError(f"at most {MAX_GRIPPERS} grippers")
        speed = as_positive(speed, "gripper speed", "m/s")
        if not np.all(np.isfinite(np.asarray(position, dtype=np.float64))):
            raise ValueError("gripper position must be finite")
        g = Gripper(len(self.grippers), np.asarray(position, dtype=np.float64).copy(), [], speed)
        self.grippers.append(g)
        return g

    def grasp(self, gripper: Gripper, state: State, point, radius: float, *,
              between_surfaces: bool = False, stiffness: float | None = None) -> np.ndarray:
        """Attach every enabled particle within ``radius`` m of ``point`` (any garment).

        ``between_surfaces``: ``radius`` is a distance between cloth surfaces, not between
        particle centres: a particle q is attached when its centre is within
        ``radius + 2 max(r_p, r_q)`` of ``point``, p being the enabled particle nearest
        ``point`` and r the particles' contact radii. Layers in contact rest that contact
        distance apart, so the grasp reaches the same layers whatever the contact
        thickness (as :func:`scenes.judge.support_relation` adds the contact radii; the
        pair distance is the solver's, ``kernels._pair_distance``).

        ``stiffness``: None, a rigid grasp (the particles follow the handle with infinite
        mass); else N/m, a compliant one: each particle is a free particle tied to its
        handle point by a spring of ``stiffness`` / (particles held), so the grasp
        yields where a rigid one would crush cloth (see ``kernels._pull_to_handle``).

        The handle jumps to ``point``. Returns the attached particle indices.
        """
        radius = as_positive(radius, "grasp radius")
        if stiffness is not None:
            stiffness = as_positive(stiffness, "grasp stiffness", "N/m")
        point = np.asarray(point, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(point)):
            raise ValueError("grasp point must be finite")
        x = state.positions().astype(np.float64)
        enabled = self.garment_enabled[self.model.data.particle_garment]
        distance = np.linalg.norm(x - point, axis=1)
        reach = np.full(len(x), radius)
        if between_surfaces and enabled.any():
            contact_radius = self.model.data.contact_radius.astype(np.float64)
            nearest = np.flatnonzero(enabled)[np.argmin(distance[enabled])]
            reach = radius + 2.0 * np.maximum(contact_radius[nearest], contact_radius)
        near = np.flatnonzero((distance <= reach) & enabled)
        self.release(gripper)
        gripper.position = point.copy()
        gripper.active = near.size > 0
        gripper.stiffness, gripper.held_count = stiffness, int(near.size)
        self.attach[near] = gripper.index
        self.attach_offset[near] = (x[near] - point).astype(np.float32)
        self.grasp_positions = x.astype(np.float32)
        self._dirty = True
        return near

    def release(self, gripper: Gripper, duration: float = 0.0) -> None:
        """Let go of the grasped particles: at once, or, for a compliant grasp, loosening
        it linearly over ``duration`` s of simulated time (tethers go at once); then they
        are detached. A rigid grasp lets go at once."""
        duration = float(duration)
        if not (math.isfinite(duration) and duration >= 0.0):
            raise ValueError(f"release duration must be a finite number of s >= 0, got {duration}")
        if duration > 0.0 and gripper.active and gripper.stiffness is not None:
            gripper.release_time, gripper.release_elapsed = duration, 0.0
            self._dirty = True  # the tethers go
            return
        held = self.attach == gripper.index
        self.attach[held] = -1
        self.attach_offset[held] = 0.0
        gripper.active = False
        gripper.release_time = gripper.release_elapsed = 0.0
        gripper.stiffness, gripper.held_count = None, 0
        self._dirty = True

    def _finish_releases(self) -> None:
        for g in self.grippers:
            if g.release_time > 0.0 and g.release_elapsed >= g.release_time:
                self.release(g)

    def move_to(self, gripper: Gripper, target, speed: float | None = None) -> None:
        """Queue a straight move of the handle to ``target`` (3,) m at ``speed`` m/s."""
        self.follow(gripper, [target], speed)

    def follow(self, gripper: Gripper, waypoints, speed: float | None = None) -> None:
        """Queue waypoints (K,3) m, visited in order at ``speed`` m/s."""
        wp = np.asarray(waypoints, dtype=np.float64).reshape(-1, 3)
        if not np.all(np.isfinite(wp)):
            raise ValueError("waypoints must be finite")
        if speed is not None:
            gripper.speed = as_positive(speed, "gripper speed", "m/s")
        gripper.waypoints.extend(p.copy() for p in wp)

    def stop(self, gripper: Gripper) -> None:
        """Drop the gripper's remaining waypoints: the handle stays where it is."""
        gripper.waypoints.clear()

    def held_particles(self, gripper: Gripper) -> np.ndarray:
        return np.flatnonzero(self.attach == gripper.index)

    def advance(self, dt: float) -> np.ndarray:
        """Move every handle along its waypoints for ``dt`` s; return the
        handle positions [m] and grips (:meth:`Gripper.grip`, N/m) at the start and end
        of the frame, shape (2, MAX_GRIPPERS, 4)."""
        ends = np.zeros((2, MAX_GRIPPERS, 4), dtype=np.float32)
        for g in self.grippers:
            ends[0, g.index, :3] = g.position
            ends[0, g.index, 3] = g.grip()
            if g.release_time > 0.0:
                g.release_elapsed += dt
            budget = g.speed * dt
            while g.waypoints and budget > 0:
                delta = g.waypoints[0] - g.position
                dist = float(np.linalg.norm(delta))
                if dist <= budget:
                    g.position = g.waypoints.pop(0).copy()
                    budget -= dist
                else:
                    g.position = g.position + delta * (budget / dist)
                    budget = 0.0
            ends[1, g.index, :3] = g.position
            ends[1, g.index, 3] = g.grip()
        return ends

    def sync(self) -> None:
        """Refresh the device copies of the attachment and enable masks if they changed
        (and detach the particles of a release that has run its course)."""
        self._finish_releases()
        if not self._dirty:
            return
        self._update_tethers()
        self.attach_d.from_numpy(self.attach)
        self.attach_offset_d.from_numpy(self.attach_offset)
        self.tether_d.from_numpy(self.tether)
        self.tether_length_d.from_numpy(self.tether_length)
        enabled = self.garment_enabled[self.model.data.particle_garment].astype(np.int32)
        self.enabled_d.from_numpy(enabled)
        self._dirty = False

    def _update_tethers(self) -> None:
        """Anchor every free particle of a garment with rigidly grasped particles to its
        nearest grasped particle along the rest surface (Dijkstra over the springs' rest lengths),
        at that distance [m]: the farthest it may get from the anchor unstretched."""
        from scipy.sparse.csgraph import dijkstra

        self.tether[:] = -1
        self.tether_length[:] = 0.0
        # Only under rigid grasps: a tether ends at its anchor's handle point, and a
        # compliant grasp's particle lags its handle; dragged along the floor, tethers and
        # the grasp pulled against each other until the simulation diverged.
        compliant = [g.index for g in self.grippers if g.stiffness is not None]
        held = np.flatnonzero((self.attach >= 0) & ~np.isin(self.attach, compliant))
        if held.size == 0:
            return
        dist, _, source = dijkstra(
            self.model.spring_graph, directed=False, indices=held, min_only=True,
            return_predecessors=True,
        )  # fmt: skip
        reached = np.isfinite(dist) & (self.attach < 0)
        self.tether[reached] = source[reached]
        self.tether_length[reached] = dist[reached]
        if self.grasp_positions is not None:
            # Where a garment is already stretched beyond its rest distance from the grasp
            # (a pile pressed it so), a rest-length tether would snap it back within one
            # substep: 7 mm in 0.4 ms is 18 m/s, and a 4 cm washer pile's retrieval
            # diverged (> 40 m/s) at its start. From there on it only keeps it from more.
            x = self.grasp_positions.astype(np.float64)
            now = np.linalg.norm(x[reached] - x[source[reached]], axis=1)
            self.tether_length[reached] = np.maximum(dist[reached], now)

    # Snapshots --------------------------------------------------------------------------
    def snapshot(self) -> dict:
        return dict(
            attach=self.attach.copy(),
            attach_offset=self.attach_offset.copy(),
            garment_enabled=self.garment_enabled.copy(),
            grippers=copy.deepcopy(self.grippers),
            grasp_positions=None if self.grasp_positions is None
            else self.grasp_positions.copy(),
        )

    def restore(self, snap: dict) -> None:
        self.attach[:] = snap["attach"]
        self.attach_offset[:] = snap["attach_offset"]
        self.garment_enabled[:] = snap["garment_enabled"]
        self.enabled_version += 1
        self.grippers = copy.deepcopy(snap["grippers"])
        grasped = snap.get("grasp_positions")
        self.grasp_positions = None if grasped is None else grasped.copy()
        self._dirty = True
