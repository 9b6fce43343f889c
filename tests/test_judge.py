"""The judge's rules (scenes/judge.py), one test per rule, on synthetic cloth: no simulator.

Each test is built so that it fails when its rule is removed or replaced by the old one
(particle counts, absolute outside fractions, an unjudged pick-and-place, a support gap
that ignores the contact distance)."""

import numpy as np
import pytest

from scenes.config import BoxRegion, JudgeConfig, SupportConfig, get_scene
from scenes.judge import (
    ADAPTATION_FAILURES,
    ActionKind,
    Judge,
    OutcomeReason,
    support_relation,
)

SOFA = get_scene("sofa")
# The sofa's pile region is x in [-0.3, ~1.0]: a sheet at x < -0.3 is outside it.
EDGE_X = SOFA.pile_region.lo[0]


def sheet(side, spacing, origin=(0.0, 0.0, 0.5)):
    """A flat square sheet of particles on a grid: (V,3) positions and (V,) areas (each
    particle stands for a spacing x spacing patch, so the total is side^2)."""
    n = int(round(side / spacing))
    u = (np.arange(n) + 0.5) * spacing
    xy = np.stack(np.meshgrid(u, u, indexing="ij"), -1).reshape(-1, 2)
    x = np.c_[xy, np.zeros(len(xy))] + np.asarray(origin)
    return x, np.full(len(x), spacing * spacing)


def judge_of(*garments, config=SOFA):
    """A Judge over garments given as (positions, areas); returns it and the stacked x."""
    xs = [g[0] for g in garments]
    offsets = np.r_[0, np.cumsum([len(x) for x in xs])]
    return Judge(config, offsets, np.concatenate([g[1] for g in garments])), np.concatenate(xs)


def on_floor(x, fraction):
    """Lower the first ``fraction`` of the particles (by x) onto the floor, outside the sofa."""
    x = x.copy()
    k = int(round(fraction * len(x)))
    low = np.argsort(x[:, 0])[:k]
    x[low] = (EDGE_X - 0.2, 0.0, 0.01)
    x[low, 0] -= 0.001 * np.arange(k)
    return x


# --------------------------------------------------------------------------- floor


def test_floor_rule_is_the_same_at_every_resolution():
    # A 0.5 m square with 3 % of its area on the floor touches it, one with 1 % does not,
    # at 4 cm and at 1 cm particle spacing alike (the paper: 50 of ~2,500 particles, 2 %).
    for spacing in (0.05, 0.01):
        x, a = sheet(0.5, spacing)
        judge, _ = judge_of((x, a))
        assert judge.floor_limit(0) == pytest.approx(0.02 * 0.25)
        assert judge.touches_floor(on_floor(x, 0.03), 0), spacing
        assert not judge.touches_floor(on_floor(x, 0.01), 0), spacing
        assert not judge.touches_floor(x, 0)


def test_small_coarse_garment_does_not_fail_on_two_particles():
    # A hat-sized garment (0.07 m^2) at a 4 cm resolution: ~45 particles. Two of them on
    # the floor are 0.0032 m^2, below the 0.004 m^2 patch any garment needs: not a touch
    # (a 2 % particle count, 0.9 particles, failed it). Five are a touch.
    x, a = sheet(0.265, 0.04)
    judge, _ = judge_of((x, a))
    two, five = on_floor(x, 2 / len(x)), on_floor(x, 5 / len(x))
    assert judge.floor_area(two, 0) == pytest.approx(2 * 0.04**2)
    assert not judge.touches_floor(two, 0)
    assert judge.touches_floor(five, 0)


def test_floor_is_outside_the_fixture_only():
    # Cloth low inside the pile region (a basket's bottom is near z = 0) is not on the floor.
    basket = get_scene("basket")
    x, a = sheet(0.2, 0.02, origin=(-0.1, -0.1, 0.01))
    judge, _ = judge_of((x, a), config=basket)
    assert judge.floor_area(x, 0) == 0.0
    assert judge.touches_floor(x + (2.0, 0.0, 0.0), 0)  # the same cloth beside the basket


# --------------------------------------------------------------------------- dragged out


def test_dragged_out_is_measured_against_the_actions_start():
    # Garment 1 already hangs 40 % outside when the action starts (an earlier action left
    # it there): unchanged, it was not dragged by this action. Dragged from 40 % to 80 %
    # outside, it was. Garment 2 goes from 0 to 28 %: dragged.
    g0 = sheet(0.2, 0.02, origin=(0.2, 0.0, 0.5))
    x1, a1 = sheet(0.5, 0.02, origin=(EDGE_X - 0.2, 0.0, 0.5))
    x2, a2 = sheet(0.5, 0.02, origin=(EDGE_X, 0.5, 0.5))
    judge, x = judge_of(g0, (x1, a1), (x2, a2))
    before = judge.outside_fractions(x)
    assert before == pytest.approx([0.0, 0.4, 0.0], abs=1e-9)
    assert judge.dragged_out(before, x, others=(1, 2)) == ()
    after = x.copy()
    s1, s2 = slice(len(g0[0]), len(g0[0]) + len(x1)), slice(len(x) - len(x2), len(x))
    after[s1] -= (0.2, 0.0, 0.0)
    after[s2] -= (0.15, 0.0, 0.0)
    assert judge.outside_fractions(after)[1:] == pytest.approx([0.8, 0.28], abs=1e-9)
    assert judge.dragged_out(before, after, others=(1, 2)) == (1, 2)
    v = judge.verdict(ActionKind.RETRIEVE, target=0, outside_before=before, x_after=x,
                      others=(1, 2), touched_floor=False)
    assert v.moved_out == () and v.reason is not OutcomeReason.OTHERS_DRAGGED_OUT


def test_outside_fraction_is_by_area():
    # Half of the particles but a tenth of the area outside: the fraction is the area's.
    inside = sheet(0.3, 0.01, origin=(0.2, 0.0, 0.5))
    outside = sheet(0.1, 0.01, origin=(EDGE_X - 0.2, 0.0, 0.5))
    x = np.concatenate([inside[0][: len(outside[0])], outside[0]])
    a = np.r_[np.full(len(outside[0]), 9e-4), outside[1]]
    judge, _ = judge_of((x, a))
    assert judge.outside_fractions(x)[0] == pytest.approx(0.1)


# --------------------------------------------------------------------------- verdicts


def test_pick_place_is_judged_on_its_garment_the_floor_and_the_others():
    g0 = sheet(0.2, 0.02, origin=(0.2, 0.0, 0.5))
    g1 = sheet(0.2, 0.02, origin=(0.2, 0.4, 0.5))
    judge, x = judge_of(g0, g1)
    before = judge.outside_fractions(x)
    n0 = len(g0[0])

    def verdict(after, touched=False):
        return judge.verdict(ActionKind.PICK_PLACE, target=0, outside_before=before,
                             x_after=after, others=(1,), touched_floor=touched).reason

    assert verdict(x) is OutcomeReason.SUCCESS
    thrown = x.copy()
    thrown[:n0] += (-1.7, 0.0, 0.0)  # placed 1.7 m away, off the sofa
    assert verdict(thrown) is OutcomeReason.ADAPTATION_OUT_OF_PILE
    assert verdict(x, touched=True) is OutcomeReason.ADAPTATION_TOUCHED_FLOOR
    dragged = x.copy()
    dragged[n0:] += (-1.0, 0.0, 0.0)
    assert verdict(dragged) is OutcomeReason.ADAPTATION_DRAGGED_OUT
    # Adaptation failures have their own reasons, and end the episode.
    assert {r for r in OutcomeReason if r.failed_adaptation} == ADAPTATION_FAILURES
    assert not OutcomeReason.OTHERS_DRAGGED_OUT.failed_adaptation


def test_retrieval_verdict_order_and_target_region():
    target_lo = np.asarray(SOFA.retrieval.target_region.lo)
    g0 = sheet(0.1, 0.01, origin=target_lo + (0.1, 0.1, 0.3))  # in the target region
    g1 = sheet(0.2, 0.02, origin=(0.2, 0.4, 0.5))
    judge, x = judge_of(g0, g1)
    before = np.zeros(2)
    kw = dict(target=0, outside_before=before, others=(1,))
    assert judge.verdict(ActionKind.RETRIEVE, x_after=x, touched_floor=False, **kw).success
    assert judge.verdict(ActionKind.RETRIEVE, x_after=x, touched_floor=True, **kw
                         ).reason is OutcomeReason.TARGET_TOUCHED_FLOOR
    short = x.copy()
    short[: len(g0[0])] = (0.3, 0.0, 0.6)  # still over the sofa
    assert judge.verdict(ActionKind.RETRIEVE, x_after=short, touched_floor=False, **kw
                         ).reason is OutcomeReason.TARGET_NOT_RETRIEVED


def test_judge_config_is_validated():
    with pytest.raises(ValueError, match="dragged_fraction"):
        JudgeConfig(dragged_fraction=1.5)
    with pytest.raises(ValueError, match="floor_min_area"):
        JudgeConfig(floor_min_area=-0.1)
    with pytest.raises(ValueError, match="offsets"):
        Judge(SOFA, np.array([0, 3, 3]), np.ones(3))
    assert isinstance(SOFA.judge, JudgeConfig) and isinstance(SOFA.support, SupportConfig)
    assert isinstance(SOFA.pile_region, BoxRegion)


# --------------------------------------------------------------------------- support


def test_support_relation_counts_area_and_the_contact_distance():
    cfg = SupportConfig()
    for spacing in (0.04, 0.01):
        # Layers in contact keep r_a + r_b apart (contact radius 0.4 x spacing each).
        r = 0.4 * spacing
        lower = sheet(0.3, spacing, origin=(0.0, 0.0, 0.5))
        upper = sheet(0.3, spacing, origin=(0.0, 0.0, 0.5 + 2 * r + 0.005))
        rel = support_relation({0: lower[0], 1: upper[0]}, {0: lower[1], 1: upper[1]}, cfg,
                               contact_radius={0: r, 1: r})
        assert rel == {0: {1}, 1: set()}, spacing
    # Without the contact distance the 4 cm layers (3.7 cm apart) are not in contact:
    # the relation would depend on the resolution.
    r = 0.4 * 0.04
    lower = sheet(0.3, 0.04, origin=(0.0, 0.0, 0.5))
    upper = sheet(0.3, 0.04, origin=(0.0, 0.0, 0.5 + 2 * r + 0.005))
    assert support_relation({0: lower[0], 1: upper[0]}, {0: lower[1], 1: upper[1]},
                            cfg) == {0: set(), 1: set()}
    # An overlap smaller than min_area is no support.
    corner = sheet(0.04, 0.01, origin=(0.0, 0.0, 0.51))
    big = sheet(0.3, 0.01, origin=(0.0, 0.0, 0.5))
    assert support_relation({0: big[0], 1: corner[0]}, {0: big[1], 1: corner[1]},
                            cfg) == {0: set(), 1: set()}
    assert support_relation({0: big[0], 1: corner[0]}, {0: big[1], 1: corner[1]},
                            SupportConfig(min_area=0.001)) == {0: {1}, 1: set()}
