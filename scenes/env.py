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
import enum
import time

import numpy as np

import taichi_garment as tg
from scenes.config import Approach, SceneConfig, get_scene
from scenes.observe import NUM_POINTS, observe, render_scene
from scenes.pile import FRAME_DT, Pile, build_pile, outside_fractions
from taichi_garment.camera import Camera, DepthNoise
from taichi_garment.garments import GarmentCategory
from taichi_garment.solver import SimulationDiverged, Snapshot


class OutcomeReason(enum.Enum):
    SUCCESS = "success"
    TARGET_TOUCHED_FLOOR = "target_touched_floor"
    OTHERS_DRAGGED_OUT = "others_dragged_out"
    TARGET_NOT_RETRIEVED = "target_not_retrieved"
    NOTHING_GRASPED = "nothing_grasped"
    DIVERGED = "diverged"


class ActionKind(enum.Enum):
    RETRIEVE = "retrieve"
    PICK_PLACE = "pick_place"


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
        moved_out: other garments that ended outside the pile region.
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
        categories=None,
        arch: str = "auto",
        num_points: int = NUM_POINTS,
        step_budget: int = 12,
        noise: DepthNoise | None = None,
    ):
        config = get_scene(scene) if isinstance(scene, str) else scene
        if categories is not None:
            config = config.replace(categories=tuple(GarmentCategory.parse(c) for c in categories))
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
        # Set record_every > 0 to keep (time s, positions (N,3)) every k frames of actions.
        self.record_every = 0
        self.frames: list[tuple[float, np.ndarray]] = []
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
        cloud = observe(render, n=self.num_points, seed=seed)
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
        self._frame_count += 1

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

    def support_relation(self) -> dict[int, set[int]]:
        """Ground-truth support: garment a -> garments resting on it (some particles of b
        lie within 3 cm above particles of a, directly over them)."""
        from scipy.spatial import cKDTree

        left = self.garments_left_ids
        pos = {g: self.garment_positions(g) for g in left}
        out: dict[int, set[int]] = {g: set() for g in left}
        for a in left:
            tree = cKDTree(pos[a][:, :2])
            for b in left:
                if a == b:
                    continue
                hits = 0
                for k, nbrs in enumerate(tree.query_ball_point(pos[b][:, :2], 0.02)):
                    if nbrs:
                        dz = pos[b][k, 2] - pos[a][nbrs, 2]
                        hits += int(np.any((dz > 0) & (dz < 0.03)))
                if hits >= 10:
                    out[a].add(b)
        return out

    # Actions ---------------------------------------------------------------------------
    def retrieve(self, point) -> Outcome:
        """Grasp at the garment particle nearest ``point`` (3,) m, follow the scene's
        retrieval trajectory, release, and judge. A success removes the garment."""
        return self._act(ActionKind.RETRIEVE, point, None)

    def pick_place(self, pick, place) -> Outcome:
        """Grasp at ``pick``, lift, carry above ``place`` (3,) m, lower, release, settle."""
        return self._act(ActionKind.PICK_PLACE, pick, np.asarray(place, float).reshape(3))

    def _act(self, kind: ActionKind, point, place) -> Outcome:
        pile = self._pile()
        if self.done:
            raise RuntimeError("the episode is over: call reset()")
        start = time.perf_counter()
        rc = self.config.retrieval
        point = np.asarray(point, dtype=np.float64).reshape(3)
        if not np.all(np.isfinite(point)):
            raise ValueError("action point must be 3 finite coordinates (m)")
        state, control, solver, model = pile.state, pile.control, pile.solver, pile.model
        enabled = control.garment_enabled[model.data.particle_garment]
        x = state.positions().astype(np.float64)
        candidates = np.flatnonzero(enabled)
        nearest = candidates[np.argmin(np.linalg.norm(x[candidates] - point, axis=1))]
        grasp = x[nearest]
        self.steps += 1
        if np.linalg.norm(grasp - point) > rc.snap_distance:
            if kind is ActionKind.RETRIEVE or self.steps >= self.step_budget:
                self.done = True
            return Outcome(
                False,
                OutcomeReason.NOTHING_GRASPED,
                kind,
                None,
                None,
                rc.approach,
                (),
                (),
                0.0,
                time.perf_counter() - start,
            )
        target = int(model.data.particle_garment[nearest])
        held_particles = control.grasp(self._gripper, state, grasp, rc.grasp_radius)
        held = tuple(sorted(set(model.data.particle_garment[held_particles].tolist())))
        if kind is ActionKind.RETRIEVE:
            waypoints = _resolve_waypoints(grasp, rc.waypoints)
        else:
            lift = rc.place_lift
            waypoints = [grasp + (0, 0, lift), place + (0, 0, lift), place + (0, 0, 0.03)]
        control.follow(self._gripper, waypoints, rc.speed)
        sim = 0.0
        reason = OutcomeReason.SUCCESS
        target_slice = model.garment_slice(target)
        floor_limit = rc.floor_fraction * (target_slice.stop - target_slice.start)
        try:
            while self._gripper.moving:
                solver.step(state, state, control, FRAME_DT)
                sim += FRAME_DT
                self._record(state, sim)
                if kind is ActionKind.RETRIEVE:
                    xt = state.positions()[target_slice]
                    # The floor, not the fixture's own bottom (a basket's is near z = 0).
                    on_floor = (xt[:, 2] < rc.floor_height) & ~self.config.pile_region.contains(xt)
                    if on_floor.sum() > floor_limit:
                        reason = OutcomeReason.TARGET_TOUCHED_FLOOR
                        break
            control.release(self._gripper)
            for _ in range(round(rc.release_settle_time / FRAME_DT)):
                solver.step(state, state, control, FRAME_DT)
                sim += FRAME_DT
                self._record(state, sim)
        except SimulationDiverged:
            control.release(self._gripper)
            self.done = True
            return Outcome(
                False,
                OutcomeReason.DIVERGED,
                kind,
                target,
                tuple(grasp),
                rc.approach,
                held,
                (),
                sim,
                time.perf_counter() - start,
            )
        x = state.positions()
        outside = outside_fractions(self.config, model, x)
        others = [g for g in self.garments_left_ids if g != target]
        moved_out = tuple(g for g in others if outside[g] > rc.dragged_fraction)
        if reason is OutcomeReason.SUCCESS:
            if moved_out:
                reason = OutcomeReason.OTHERS_DRAGGED_OUT
            elif kind is ActionKind.RETRIEVE:
                in_target = rc.target_region.contains(x[target_slice]).mean()
                if in_target <= 0.5:
                    reason = OutcomeReason.TARGET_NOT_RETRIEVED
        success = reason is OutcomeReason.SUCCESS
        if kind is ActionKind.RETRIEVE:
            if success:
                control.set_garment_enabled(target, False)
                self.retrieved.append(target)
            else:
                self.done = True
        if not self.garments_left_ids or self.steps >= self.step_budget:
            self.done = True
        return Outcome(
            success,
            reason,
            kind,
            target,
            tuple(float(c) for c in grasp),
            rc.approach,
            held,
            moved_out,
            sim,
            time.perf_counter() - start,
        )


def _resolve_waypoints(start: np.ndarray, waypoints) -> list[np.ndarray]:
    """Fill each ``None`` coordinate from the previous waypoint (the grasp point first)."""
    out, current = [], np.asarray(start, dtype=np.float64)
    for wp in waypoints:
        current = np.array([current[k] if c is None else c for k, c in enumerate(wp)], float)
        out.append(current)
    return out
