"""GarmentPileEnv: retrieve garments one at a time from a pile, or reorganise it.

    env = GarmentPileEnv("washer", seed=0)
    obs = env.reset()
    outcome = env.retrieve(obs.points[123])     # grasp, follow the scene's trajectory, judge
    snap = env.snapshot()                       # try many actions from one identical pile
    env.restore(snap)
    outcome = env.pick_place(obs.points[5], obs.points[900])

The grasp attaches every particle within the scene's grasp radius, of any garment, as the
original code does: entangled neighbours come along, which is what makes retrieval hard.
"""

from __future__ import annotations

import dataclasses
import time

import numpy as np

import taichi_garment as tg
from scenes.config import OBSERVATION_POINTS, Approach, SceneConfig, get_scene
from scenes.judge import ActionKind, Judge, OutcomeReason, particle_areas, support_relation
from scenes.observe import observation_cloud, render_scene
from scenes.pile import FRAME_DT, Pile, build_pile
from taichi_garment.camera import Camera, DepthNoise
from taichi_garment.garments import GarmentCategory
from taichi_garment.solver import SimulationDiverged, Snapshot

__all__ = ["ActionKind", "EnvSnapshot", "GarmentPileEnv", "Observation", "Outcome",
           "OutcomeReason"]


@dataclasses.dataclass(frozen=True)
class Observation:
    """What the robot sees: garment points only (fixture removed), world frame, metres.

    Attributes:
        points: (N,3) float32, FPS-downsampled garment points (N = num_points).
        garment_ids: (N,) int32 garment index of each point.
        depth: (H,W) float32 z-depth, m (+inf where nothing was hit).
        camera: the scene camera.
        garments_left: garments still in the pile.
        padded: fewer than N garment points were visible; points repeat.
        categories: category name per garment index.
    """

    points: np.ndarray
    garment_ids: np.ndarray
    depth: np.ndarray
    camera: Camera
    garments_left: int
    padded: bool
    categories: tuple[str, ...]


@dataclasses.dataclass(frozen=True)
class Outcome:
    """Result of one action.

    Attributes:
        success: the action achieved its goal under the scene's judge.
        reason: why (SUCCESS or the failure).
        kind: retrieval or pick-and-place.
        target: garment index grasped at the action point (None if nothing was grasped).
        grasp_point: (3,) m, the garment particle the action point snapped to.
        approach: the heuristic gripper orientation used.
        held: garment indices with particles in the gripper (the target and neighbours).
        moved_out: other garments this action dragged out of the pile region.
        sim_time: s simulated; wall_time: s taken.
    """

    success: bool
    reason: OutcomeReason
    kind: ActionKind
    target: int | None
    grasp_point: tuple[float, float, float] | None
    approach: Approach
    held: tuple[int, ...]
    moved_out: tuple[int, ...]
    sim_time: float
    wall_time: float


@dataclasses.dataclass(frozen=True)
class EnvSnapshot:
    sim: Snapshot
    steps: int
    done: bool
    retrieved: tuple[int, ...]


class GarmentPileEnv:
    """A garment pile in one scene, with retrieval and pick-and-place actions.

    Args:
        scene: a registered scene name or a :class:`SceneConfig`.
        seed: pile seed used by :meth:`reset` when it is given none.
        garments: number of garments (default: the scene's range).
        resolution: garment edge length, m (default per category).
        resolution_scale: each category's default edge length times this (default: the
            scene's ``resolution_scale``); not together with ``resolution``.
        categories: restrict the garment categories (e.g. a held-out split).
        arch: Taichi arch, used only if Taichi is not initialised yet.
        num_points: observation size N.
        step_budget: actions per episode before it ends.
        noise: optional depth noise for sim-to-real studies.
    """

    def __init__(
        self,
        scene: str | SceneConfig,
        *,
        seed: int = 0,
        garments: int | None = None,
        resolution: float | None = None,
        resolution_scale: float | None = None,
        categories=None,
        arch: str = "auto",
        num_points: int = OBSERVATION_POINTS,
        step_budget: int = 12,
        noise: DepthNoise | None = None,
    ):
        config = get_scene(scene) if isinstance(scene, str) else scene
        if categories is not None:
            config = config.replace(categories=tuple(GarmentCategory.parse(c) for c in categories))
        if resolution_scale is not None:
            if resolution is not None:
                raise ValueError("give resolution or resolution_scale, not both")
            config = config.replace(resolution_scale=float(resolution_scale))
        if num_points < 1 or step_budget < 1:
            raise ValueError("num_points and step_budget must be >= 1")
        self.config = config
        self.seed = int(seed)
        self.num_garments = garments
        self.resolution = resolution
        self.num_points = int(num_points)
        self.step_budget = int(step_budget)
        self.noise = noise
        tg.ensure_init(arch)
        self.camera = config.camera.camera()
        self.pile: Pile | None = None
        self.steps = 0
        self.done = True
        self.retrieved: list[int] = []
        self._gripper = None
        self._judge: Judge | None = None
        # Set record_every > 0 to keep (time s, positions (N,3)) every k frames of actions in
        # ``frames``, and (time s, gripper handle (3,) m, holding) of the same frames in
        # ``handle_frames``.
        self.record_every = 0
        self.frames: list[tuple[float, np.ndarray]] = []
        self.handle_frames: list[tuple[float, np.ndarray, bool]] = []
        # Called with the simulated time (s) after every frame of an action (progress bars).
        self.on_frame = None
        self._frame_count = 0

    # Episode ---------------------------------------------------------------------------
    @property
    def scene_name(self) -> str:
        return self.config.name

    @property
    def pile_seed(self) -> int:
        return self._pile().seed

    def reset(self, seed: int | None = None) -> Observation:
        """Build and settle a new pile (same seed, same pile) and observe it."""
        if seed is not None:
            self.seed = int(seed)
        self.pile = build_pile(
            self.config, self.seed, num_garments=self.num_garments, resolution=self.resolution
        )
        self._gripper = self.pile.control.add_gripper(speed=self.config.retrieval.speed)
        self._judge = Judge.for_model(self.config, self.pile.model)
        self.steps = 0
        self.done = False
        self.retrieved = []
        return self.observe()

    def _pile(self) -> Pile:
        if self.pile is None:
            raise RuntimeError("call reset() first")
        return self.pile

    @property
    def garments_left_ids(self) -> tuple[int, ...]:
        control = self._pile().control
        return tuple(int(g) for g in np.flatnonzero(control.garment_enabled))

    @property
    def garments_left(self) -> int:
        return len(self.garments_left_ids)

    def garment_positions(self, g: int) -> np.ndarray:
        """(Vg,3) float32 particle positions of garment g, m."""
        pile = self._pile()
        return pile.state.positions()[pile.model.garment_slice(g)]

    def observe(self, seed: int = 0) -> Observation:
        """Render the scene camera and sample the garment point cloud."""
        pile = self._pile()
        render = render_scene(
            self.camera,
            pile.fixture,
            pile.model,
            pile.state.positions(),
            pile.control.garment_enabled,
            noise=self.noise,
        )
        cloud = observation_cloud(render, n=self.num_points, seed=seed)
        return Observation(
            points=cloud.points,
            garment_ids=cloud.garment_ids,
            depth=render.depth,
            camera=self.camera,
            garments_left=self.garments_left,
            padded=cloud.padded,
            categories=tuple(m.category.value for m in pile.garments),
        )

    def _record(self, state, t: float) -> None:
        if self.record_every and self._frame_count % self.record_every == 0:
            self.frames.append((t, state.positions()))
            g = self._gripper
            self.handle_frames.append((t, np.array(g.position, dtype=np.float64), g.active))
        self._frame_count += 1
        if self.on_frame is not None:
            self.on_frame(t)

    def snapshot(self) -> EnvSnapshot:
        pile = self._pile()
        return EnvSnapshot(
            pile.solver.snapshot(pile.state, pile.control),
            self.steps,
            self.done,
            tuple(self.retrieved),
        )

    def restore(self, snap: EnvSnapshot) -> None:
        pile = self._pile()
        pile.solver.restore(snap.sim, pile.state, pile.control)
        self._gripper = pile.control.grippers[0]
        self.steps, self.done, self.retrieved = snap.steps, snap.done, list(snap.retrieved)

    @property
    def judge(self) -> Judge:
        """The scene's rules over this pile's particles (:mod:`scenes.judge`)."""
        self._pile()
        return self._judge

    def support_relation(self) -> dict[int, set[int]]:
        """Ground-truth support among the garments left: a -> garments resting on it
        (:func:`scenes.judge.support_relation`, the scene's ``support`` parameters)."""
        pile = self._pile()
        model = pile.model
        areas = particle_areas(model)
        radius = model.data.contact_radius
        left = self.garments_left_ids
        return support_relation(
            {g: self.garment_positions(g) for g in left},
            {g: areas[model.garment_slice(g)] for g in left},
            self.config.support,
            contact_radius={g: float(radius[model.garment_slice(g)].mean()) for g in left},
        )

    # Actions ---------------------------------------------------------------------------
    def retrieve(self, point) -> Outcome:
        """Grasp at the garment particle nearest ``point`` (3,) m, follow the scene's
        retrieval trajectory, release, and judge. A success removes the garment; a failure
        ends the episode."""
        return self._act(ActionKind.RETRIEVE, point, None)

    def pick_place(self, pick, place) -> Outcome:
        """Grasp at ``pick``, lift, carry above ``place`` (3,) m, lower, release, settle, and
        judge; a failed adaptation (its garment out of the pile or on the floor, or another
        garment dragged out) ends the episode."""
        return self._act(ActionKind.PICK_PLACE, pick, np.asarray(place, float).reshape(3))

    def _act(self, kind: ActionKind, point, place) -> Outcome:
        if self.done:
            raise RuntimeError("the episode is over: call reset()")
        start = time.perf_counter()
        point = np.asarray(point, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(point)):
            raise ValueError("action point must be 3 finite coordinates (m)")
        self.steps += 1
        grasp = self._snap(point)
        if grasp is None:
            if kind is ActionKind.RETRIEVE or self.steps >= self.step_budget:
                self.done = True
            return self._outcome(kind, OutcomeReason.NOTHING_GRASPED, start)
        target, held = self._grasp(grasp)
        outside_before = self.judge.outside_fractions(self._pile().state.positions())
        motion = _Motion()
        try:
            self._follow(kind, grasp, place, target, held, motion)
        except SimulationDiverged:
            self._pile().control.release(self._gripper)
            self.done = True
            return self._outcome(kind, OutcomeReason.DIVERGED, start, target=target,
                                 grasp=grasp, held=held, sim_time=motion.sim_time)
        others = [g for g in self.garments_left_ids if g != target]
        verdict = self.judge.verdict(kind, target=target, outside_before=outside_before,
                                     x_after=self._pile().state.positions(), others=others,
                                     touched_floor=motion.touched_floor)
        self._keep_books(kind, target, verdict.success)
        return self._outcome(kind, verdict.reason, start, target=target, grasp=grasp,
                             held=held, moved_out=verdict.moved_out,
                             sim_time=motion.sim_time)

    def _snap(self, point: np.ndarray) -> np.ndarray | None:
        """The enabled garment particle nearest ``point``, or None beyond the snap distance."""
        pile = self._pile()
        enabled = pile.control.garment_enabled[pile.model.data.particle_garment]
        x = pile.state.positions().astype(np.float64)
        candidates = np.flatnonzero(enabled)
        nearest = candidates[np.argmin(np.linalg.norm(x[candidates] - point, axis=1))]
        if np.linalg.norm(x[nearest] - point) > self.config.retrieval.snap_distance:
            return None
        return x[nearest]

    def _grasp(self, grasp: np.ndarray) -> tuple[int, tuple[int, ...]]:
        """Attach every particle within the grasp radius of the grasp point's cloth surface
        (any garment: a grasp reaches into the layer below, as the paper's does); the
        target (the garment of the snapped particle) and every garment held."""
        pile = self._pile()
        model, x = pile.model, pile.state.positions().astype(np.float64)
        nearest = int(np.argmin(np.linalg.norm(x - grasp, axis=1)))
        target = int(model.data.particle_garment[nearest])
        held_particles = pile.control.grasp(self._gripper, pile.state, grasp,
                                            self.config.retrieval.grasp_radius,
                                            between_surfaces=True,
                                            stiffness=self.config.retrieval.grasp_stiffness)
        held = tuple(sorted(set(model.data.particle_garment[held_particles].tolist())))
        return target, held

    def _waypoints(self, kind: ActionKind, grasp: np.ndarray, place) -> list[np.ndarray]:
        rc = self.config.retrieval
        if kind is ActionKind.RETRIEVE:
            return resolve_waypoints(grasp, rc.waypoints)
        lift = rc.place_lift
        return [grasp + (0, 0, lift), place + (0, 0, lift), place + (0, 0, 0.03)]

    def _follow(self, kind: ActionKind, grasp: np.ndarray, place, target: int,
                held: tuple[int, ...], motion: _Motion) -> None:
        """Carry, lower (a retrieval, see :meth:`_lower`), release and settle, recording in
        ``motion`` the simulated time and whether the target touched the floor: checked
        every frame of a retrieval's carry (it ends over the floor beside the fixture, so
        not while it is lowered there or after the release) and of a
        pick-and-place's carry and settle (it must end in the pile). A retrieval that
        touched the floor stops there."""
        pile = self._pile()
        state, control, solver = pile.state, pile.control, pile.solver
        rc = self.config.retrieval
        control.follow(self._gripper, self._waypoints(kind, grasp, place), rc.speed)

        def step() -> None:
            solver.step(state, state, control, FRAME_DT)
            motion.sim_time += FRAME_DT
            self._record(state, motion.sim_time)

        while self._gripper.moving:
            step()
            if self.judge.touches_floor(state.positions(), target):
                motion.touched_floor = True
                if kind is ActionKind.RETRIEVE:
                    break
        if kind is ActionKind.RETRIEVE and not motion.touched_floor:
            self._lower(held, step)
        control.release(self._gripper, duration=rc.release_time)
        for _ in range(round(rc.release_settle_time / FRAME_DT)):
            step()
            if kind is ActionKind.PICK_PLACE and not motion.touched_floor:
                motion.touched_floor = self.judge.touches_floor(state.positions(), target)

    def _lower(self, held: tuple[int, ...], step) -> None:
        """Lower the held garments over the target region until their lowest particle is
        ``release_clearance`` m above the region's floor or they rest on something (their
        centre of area went down by less than a quarter of the handle's travel over
        LOWER_REST_FRAMES frames), as a robot sets a garment down before letting go.

        The centre, not the lowest particle: a garment carried over swings, and its lowest
        particle rose while the handle went down often enough to stop the lowering half a
        metre up (a sofa dress dropped from 0.58 m landed 35 % inside the basket). Every
        held garment, not the target alone: one hanging below the target, already on the
        floor, was pressed into it by the handle until the simulation diverged."""
        pile = self._pile()
        rc = self.config.retrieval
        floor = rc.target_region.lo[2] + rc.release_clearance
        s = np.r_[tuple(pile.model.garment_slice(g) for g in held)]
        weights = self.judge.areas[s] / self.judge.areas[s].sum()

        def heights() -> tuple[float, float]:
            z = pile.state.positions()[s, 2]
            return float(z.min()), float(weights @ z)

        lowest, centre = heights()
        if lowest <= floor:
            return
        # Down towards the floor itself, not by the lowest particle's height now: a
        # swinging garment's lowest particle is lower at some frames than at others.
        goal = np.array(self._gripper.position, dtype=np.float64)
        goal[2] = floor
        pile.control.follow(self._gripper, [goal], rc.speed)
        centres = [centre]
        while self._gripper.moving:
            step()
            lowest, centre = heights()
            centres.append(centre)
            if lowest <= floor:
                break
            if len(centres) > LOWER_REST_FRAMES:
                went_down = centres[-1 - LOWER_REST_FRAMES] - centres[-1]
                if went_down < 0.25 * rc.speed * FRAME_DT * LOWER_REST_FRAMES:
                    break
        pile.control.stop(self._gripper)

    def _keep_books(self, kind: ActionKind, target: int, success: bool) -> None:
        if kind is ActionKind.RETRIEVE and success:
            self._pile().control.set_garment_enabled(target, False)
            self.retrieved.append(target)
        elif not success:
            self.done = True  # a failed retrieval or a failed adaptation ends the episode
        if not self.garments_left_ids or self.steps >= self.step_budget:
            self.done = True

    def _outcome(self, kind: ActionKind, reason: OutcomeReason, start: float, *,
                 target: int | None = None, grasp: np.ndarray | None = None,
                 held: tuple[int, ...] = (), moved_out: tuple[int, ...] = (),
                 sim_time: float = 0.0) -> Outcome:
        return Outcome(
            success=reason is OutcomeReason.SUCCESS,
            reason=reason,
            kind=kind,
            target=target,
            grasp_point=None if grasp is None else tuple(float(c) for c in grasp),
            approach=self.config.retrieval.approach,
            held=held,
            moved_out=moved_out,
            sim_time=float(sim_time),
            wall_time=time.perf_counter() - start,
        )


@dataclasses.dataclass
class _Motion:
    """What an action's motion has done so far (kept when the simulation diverges)."""

    sim_time: float = 0.0
    touched_floor: bool = False


#: Frames over which a lowered garment that stopped going down counts as resting: 0.25 s,
#: 15 cm of the handle's travel at 0.6 m/s, longer than a carried garment's swing moves
#: its centre up.
LOWER_REST_FRAMES = 15


def resolve_waypoints(start: np.ndarray, waypoints) -> list[np.ndarray]:
    """Fill each ``None`` coordinate from the previous waypoint (the grasp point first)."""
    out, current = [], np.asarray(start, dtype=np.float64)
    for wp in waypoints:
        current = np.array([current[k] if c is None else c for k, c in enumerate(wp)], float)
        out.append(current)
    return out
