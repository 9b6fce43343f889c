"""GarmentPileEnv: actions, the judge, snapshots, and the retrieval demo CLI."""

import subprocess
import sys

import numpy as np
import pytest
from physics_helpers import run

from scenes.config import BoxRegion, get_scene
from scenes.env import ActionKind, GarmentPileEnv, OutcomeReason
from taichi_garment.garments import GarmentCategory

SMALL = ("skirt", "underpants", "hat", "top")


@pytest.fixture(scope="module")
def env(ti_cpu):
    env = GarmentPileEnv("sofa", seed=3, garments=2, resolution=0.04, categories=SMALL)
    env.reset()
    return env


@pytest.fixture(scope="module")
def start(env):
    return env.snapshot(), env.observe()


def _highest_point_of(obs, garment):
    pts = obs.points[obs.garment_ids == garment]
    return pts[np.argmax(pts[:, 2])]


@pytest.fixture(scope="module")
def retrievable(env, start):
    """(grasp point, garment) of a retrieval that succeeds from the start pile: the
    highest point of the top garment first, then of the other, then a few random points
    (whether a garment lands inside the target region depends on how it swings)."""
    snap, obs = start
    top = int(obs.garment_ids[np.argmax(obs.points[:, 2])])
    rng = np.random.default_rng(0)
    candidates = [_highest_point_of(obs, top), _highest_point_of(obs, 1 - top)]
    candidates += list(obs.points[rng.choice(len(obs.points), 6, replace=False)])
    for point in candidates:
        env.restore(snap)
        out = env.retrieve(point)
        if out.success:
            env.restore(snap)
            return point, out.target
    env.restore(snap)
    pytest.fail("no successful retrieval among 8 grasp points of the test pile")


def test_observation_shapes(env, start):
    _, obs = start
    assert obs.points.shape == (4096, 3) and obs.points.dtype == np.float32
    assert obs.garment_ids.shape == (4096,)
    assert obs.garments_left == 2 and len(obs.categories) == 2
    assert obs.depth.shape == (480, 640)


def test_successful_retrieval_removes_the_garment(env, start, retrievable):
    snap, obs = start
    env.restore(snap)
    point, top = retrievable
    out = env.retrieve(point)
    assert out.kind is ActionKind.RETRIEVE
    assert out.success and out.reason is OutcomeReason.SUCCESS, out
    assert out.target == top and out.moved_out == ()
    after = env.observe()
    assert after.garments_left == 1 and top not in set(after.garment_ids.tolist())
    assert not env.done


def test_a_retrieval_sets_the_garment_down_before_letting_go(env, start, retrievable):
    """Lowered over the target region until the garment's lowest particle is
    release_clearance above its floor: released there, not from where a swing of the
    carried garment stopped the lowering (each frame's lowest particle and grip kept)."""
    snap, _ = start
    point, target = retrievable
    env.restore(snap)
    pile = env.pile
    s = pile.model.garment_slice(target)
    frames = []
    # held: gripping, not yet loosening (a compliant grasp lets go over release_time)
    env.on_frame = lambda t: frames.append((float(pile.state.positions()[s, 2].min()),
                                            env._gripper.active
                                            and env._gripper.release_time == 0.0))
    try:
        assert env.retrieve(point).success
    finally:
        env.on_frame = None
        env.restore(snap)
    rc = env.config.retrieval
    held = [z for z, active in frames if active]
    assert held[-1] <= rc.target_region.lo[2] + rc.release_clearance + 0.02


def test_restore_replays_identically(env, start):
    snap, obs = start
    env.restore(snap)
    p = obs.points[100]
    first = env.retrieve(p)
    x1 = env.pile.state.positions()
    env.restore(snap)
    second = env.retrieve(p)
    assert (first.reason, first.target, first.sim_time) == (
        second.reason,
        second.target,
        second.sim_time,
    )
    assert np.array_equal(x1, env.pile.state.positions())


def test_point_far_from_garments_grasps_nothing(env, start):
    snap, _ = start
    env.restore(snap)
    out = env.retrieve((5.0, 5.0, 5.0))
    assert out.reason is OutcomeReason.NOTHING_GRASPED and not out.success
    assert env.done
    with pytest.raises(RuntimeError, match="episode is over"):
        env.retrieve((0.0, 0.0, 0.5))


def test_low_carry_touches_the_floor(ti_cpu):
    cfg = get_scene("sofa")
    low = cfg.replace(
        retrieval=cfg.retrieval.__class__(
            **{
                **cfg.retrieval.__dict__,
                "waypoints": ((None, None, 0.6), (-0.6, None, 0.1), (-0.9, -1.3, 0.1)),
            }
        )
    )
    env = GarmentPileEnv(low, seed=3, garments=2, resolution=0.04, categories=SMALL)
    obs = env.reset()
    out = env.retrieve(obs.points[np.argmax(obs.points[:, 2])])
    assert out.reason is OutcomeReason.TARGET_TOUCHED_FLOOR
    assert env.done


def test_wide_grasp_drags_the_neighbour_out(ti_cpu):
    cfg = get_scene("sofa")
    wide = cfg.replace(
        retrieval=cfg.retrieval.__class__(**{**cfg.retrieval.__dict__, "grasp_radius": 0.19})
    )
    env = GarmentPileEnv(wide, seed=3, garments=2, resolution=0.04, categories=SMALL)
    obs = env.reset()
    # The visible point of one garment nearest the other: a 19 cm grasp takes both.
    a, b = (obs.points[obs.garment_ids == g] for g in env.garments_left_ids)
    gap = np.linalg.norm(a[:, None] - b[None], axis=2).min(axis=1)
    assert gap.min() < 0.1
    frames = []
    env.on_frame = lambda t: frames.append((float(env.pile.state.positions()[:, 2].min()),
                                            env._gripper.active
                                            and env._gripper.release_time == 0.0))
    out = env.retrieve(a[np.argmin(gap)])
    assert len(out.held) == 2  # both garments came along
    assert out.reason is OutcomeReason.OTHERS_DRAGGED_OUT and out.moved_out
    # Both are lowered as one: let go at the first frame either is down, not pressed into
    # the floor until the other is.
    rc = wide.retrieval
    down = [z <= rc.target_region.lo[2] + rc.release_clearance for z, active in frames if active]
    assert sum(down) <= 1


def test_pick_place_moves_the_garment(env, start):
    snap, obs = start
    env.restore(snap)
    g = int(obs.garment_ids[0])
    pick = _highest_point_of(obs, g)
    before = env.garment_positions(g)
    k = int(np.argmin(np.linalg.norm(before - pick, axis=1)))  # the grasped particle
    place = before[k] + np.array([0.0, 0.3 if before[k, 1] < 0 else -0.3, 0.0])
    env.record_every, env.frames = 1, []
    out = env.pick_place(pick, place)
    env.record_every = 0
    assert out.kind is ActionKind.PICK_PLACE and out.target == g
    track = np.array([x[env.pile.model.garment_slice(g)][k] for _, x in env.frames])
    # Carried to 3 cm above the place point, then released.
    assert np.linalg.norm(track - (place + (0, 0, 0.03)), axis=1).min() < 0.01
    assert track[:, 2].max() > place[2] + 0.1  # lifted on the way
    assert env.observe().garments_left == 2  # nothing was removed


def test_categories_are_validated(ti_cpu):
    with pytest.raises(ValueError, match="unknown garment category 'sock'"):
        GarmentPileEnv("basket", categories=["sock"])
    assert BoxRegion  # the judge's regions are plain data
    assert GarmentCategory.TOP.value in SMALL


def test_retrieve_cli_bad_point_is_one_line():
    out = subprocess.run(
        [sys.executable, "-m", "scenes.retrieve", "washer", "--point", "1,2"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 2
    lines = [ln for ln in out.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "--point must be three numbers" in lines[0]


def test_pick_place_onto_the_floor_fails_and_ends_the_episode(env, start):
    # Placing a garment on the floor beside the sofa was a "successful" adaptation; the
    # judge fails it (its own reason) and the episode ends, as after a failed retrieval.
    snap, obs = start
    env.restore(snap)
    g = int(obs.garment_ids[np.argmax(obs.points[:, 2])])
    out = env.pick_place(_highest_point_of(obs, g), (-1.2, 0.0, 0.0))
    assert not out.success and out.target == g
    assert out.reason is OutcomeReason.ADAPTATION_TOUCHED_FLOOR, out
    assert out.reason.failed_adaptation and env.done
    env.restore(snap)
    assert not env.done  # restore brings the episode back


def test_garment_left_outside_before_the_action_is_not_dragged_by_it(env, start, retrievable):
    # Shrink the pile region so that the lower garment already lies partly outside it when
    # the retrieval starts (as if an earlier action had pulled it over the edge). Only what
    # the action adds counts: where the garment is where it was, it is not dragged out;
    # after the retrieval it is exactly when its outside fraction grew by more than the
    # rule's fraction (whether this pile's retrieval drags it depends on the pile: at
    # 2026-12 it moved 10 cm, from 45 % to 90 % outside).
    from scenes.judge import Judge

    snap, obs = start
    env.restore(snap)
    point, top = retrievable
    other = 1 - top
    xo = env.garment_positions(other)
    region = env.config.pile_region
    cut = float(np.median(xo[:, 0]))
    shrunk = BoxRegion(lo=(cut, region.lo[1], region.lo[2]), hi=region.hi)
    config, judge = env.config, env._judge
    rule = config.judge.dragged_fraction
    try:
        env.config = config.replace(pile_region=shrunk)
        env._judge = Judge.for_model(env.config, env.pile.model)
        x0 = env.pile.state.positions()
        before = env.judge.outside_fractions(x0)
        assert before[other] > rule  # absolutely, it counts as "out"
        assert env.judge.dragged_out(before, x0, [other]) == ()
        out = env.retrieve(point)
        grown = env.judge.outside_fractions(env.pile.state.positions())[other] - before[other]
    finally:
        env.config, env._judge = config, judge
    assert out.moved_out == ((other,) if grown > rule else ()), (out, grown)
    assert out.success == (grown <= rule), out


def test_support_relation_uses_the_scene_parameters(env, start):
    from scenes.config import SupportConfig

    snap, _ = start
    env.restore(snap)
    # Drop the second garment onto the middle of the first (wherever the seed put it).
    pile = env.pile
    first, second = (pile.model.garment_slice(g) for g in env.garments_left_ids)
    x, v = pile.state.positions(), pile.state.velocities()
    x[second] += (np.append(x[first, :2].mean(axis=0) - x[second, :2].mean(axis=0),
                            x[first, 2].max() + 0.03 - x[second, 2].min()))
    v[second] = 0.0
    pile.state.set_positions(x)
    pile.state.set_velocities(v)
    run(pile.solver, pile.state, pile.control, 60)
    rel = env.support_relation()
    assert set(rel) == set(env.garments_left_ids)
    assert any(rel.values())
    config = env.config
    try:
        env.config = config.replace(support=SupportConfig(min_area=1.0))  # 1 m^2: never
        assert not any(env.support_relation().values())
    finally:
        env.config = config
        env.restore(snap)
