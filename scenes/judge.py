"""The judge: every rule that decides whether an action succeeded, in one place.

The environment (:class:`scenes.env.GarmentPileEnv`) and the ground-truth baselines
(:mod:`affordance.policy`) use these rules and no copy of them. Each rule, with the paper's
rule beside it (README "The judge"):

* **Floor** (:meth:`Judge.touches_floor`): the acted-on garment touched the floor when more
  than ``max(floor_fraction x its area, floor_min_area)`` of its cloth lies below
  ``floor_height`` outside the pile region, at any frame of a retrieval's carry or of a
  whole pick-and-place. Paper: >= 50 particles (of ~2,500) below 0.05 m. Areas, not
  particle counts: the same verdict at every garment resolution.
* **Dragged out** (:meth:`Judge.dragged_out`): another garment was dragged out when its
  fraction of area outside the pile region grew by more than ``dragged_fraction`` during
  this action (measured against the action's start), for retrieval and pick-and-place
  alike. Paper: another garment left the fixture during the retrieval.
* **Retrieved** (:meth:`Judge.verdict`): more than ``target_fraction`` of the target's area
  ends in the target region.
* **Placed** (:meth:`Judge.verdict`): a pick-and-place fails when its garment ends more than
  ``placed_outside_fraction`` outside the pile region, touches the floor, or drags another
  garment out (the paper does not judge adaptations; without this a policy could escape a
  hard pile by throwing a garment out). Its reasons are its own ``ADAPTATION_*`` values.
* **Support** (:func:`support_relation`): the ground-truth "b rests on a" relation of the
  ``support`` baseline.

Parameters live in the scene config (:class:`scenes.config.JudgeConfig`, ``SupportConfig``).
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Iterable, Mapping

import numpy as np

from scenes.config import JudgeConfig, Region, SceneConfig, SupportConfig

__all__ = [
    "OutcomeReason",
    "ActionKind",
    "ADAPTATION_FAILURES",
    "Judge",
    "Verdict",
    "particle_areas",
    "support_relation",
]


class OutcomeReason(enum.Enum):
    SUCCESS = "success"
    TARGET_TOUCHED_FLOOR = "target_touched_floor"
    OTHERS_DRAGGED_OUT = "others_dragged_out"
    TARGET_NOT_RETRIEVED = "target_not_retrieved"
    NOTHING_GRASPED = "nothing_grasped"
    DIVERGED = "diverged"
    # A pick-and-place that failed: its garment ended outside the pile region, touched the
    # floor outside the fixture, or dragged another garment out.
    ADAPTATION_OUT_OF_PILE = "adaptation_out_of_pile"
    ADAPTATION_TOUCHED_FLOOR = "adaptation_touched_floor"
    ADAPTATION_DRAGGED_OUT = "adaptation_dragged_out"

    @property
    def failed_adaptation(self) -> bool:
        """A judged pick-and-place failure: it ends the episode and counts as a failed
        attempt in the success rate."""
        return self in ADAPTATION_FAILURES


ADAPTATION_FAILURES = frozenset({OutcomeReason.ADAPTATION_OUT_OF_PILE,
                                 OutcomeReason.ADAPTATION_TOUCHED_FLOOR,
                                 OutcomeReason.ADAPTATION_DRAGGED_OUT})


class ActionKind(enum.Enum):
    RETRIEVE = "retrieve"
    PICK_PLACE = "pick_place"


def particle_areas(model) -> np.ndarray:
    """(N,) float64 rest area of cloth each particle stands for, m^2: the builder lumps a
    third of every incident triangle's area into a particle's mass (mass = area x areal
    density), so the area is the mass over its garment's density."""
    data = model.data
    density = np.array([m.density for m in data.garment_materials], dtype=np.float64)
    return np.asarray(data.masses, dtype=np.float64) / density[data.particle_garment]


@dataclasses.dataclass(frozen=True)
class Verdict:
    """The judge's answer: ``reason`` (SUCCESS or the failure) and the other garments that
    this action dragged out of the pile region."""

    reason: OutcomeReason
    moved_out: tuple[int, ...]

    @property
    def success(self) -> bool:
        return self.reason is OutcomeReason.SUCCESS


class Judge:
    """The rules of one scene over one set of particles.

    Args:
        config: the scene (pile region, target region, :class:`JudgeConfig`).
        offsets: (G+1,) int, garment g owns particles ``offsets[g]:offsets[g+1]``.
        areas: (N,) m^2, rest area per particle (:func:`particle_areas`).
    """

    def __init__(self, config: SceneConfig, offsets: np.ndarray, areas: np.ndarray):
        self.rules: JudgeConfig = config.judge
        self.pile_region: Region = config.pile_region
        self.target_region: Region = config.retrieval.target_region
        self.offsets = np.asarray(offsets, dtype=np.int64)
        self.areas = np.asarray(areas, dtype=np.float64)
        if self.offsets[-1] != len(self.areas) or np.any(np.diff(self.offsets) <= 0):
            raise ValueError("offsets must split the particles into non-empty garments")
        self.garment_areas = np.add.reduceat(self.areas, self.offsets[:-1])

    @classmethod
    def for_model(cls, config: SceneConfig, model) -> Judge:
        return cls(config, model.particle_offsets, particle_areas(model))

    @property
    def num_garments(self) -> int:
        return len(self.offsets) - 1

    def _slice(self, g: int) -> slice:
        return slice(int(self.offsets[g]), int(self.offsets[g + 1]))

    def _area_fraction(self, mask: np.ndarray) -> np.ndarray:
        """(G,) fraction of each garment's area where ``mask`` (N,) holds."""
        inside = np.add.reduceat(np.where(mask, self.areas, 0.0), self.offsets[:-1])
        return inside / self.garment_areas

    # Rules ------------------------------------------------------------------------------
    def outside_fractions(self, x: np.ndarray) -> np.ndarray:
        """(G,) fraction of each garment's area outside the pile region at positions x."""
        return self._area_fraction(~self.pile_region.contains(x))

    def floor_area(self, x: np.ndarray, g: int) -> float:
        """m^2 of garment g's cloth on the floor: below ``floor_height`` and outside the pile
        region (the fixture's own bottom is not the floor)."""
        s = self._slice(g)
        xg = x[s]
        on_floor = (xg[:, 2] < self.rules.floor_height) & ~self.pile_region.contains(xg)
        return float(self.areas[s][on_floor].sum())

    def floor_limit(self, g: int) -> float:
        """m^2 of floor contact that garment g may have without failing."""
        r = self.rules
        return max(r.floor_fraction * float(self.garment_areas[g]), r.floor_min_area)

    def touches_floor(self, x: np.ndarray, g: int) -> bool:
        return self.floor_area(x, g) > self.floor_limit(g)

    def dragged_out(self, outside_before: np.ndarray, x_after: np.ndarray,
                    others: Iterable[int]) -> tuple[int, ...]:
        """The garments of ``others`` whose outside fraction grew by more than
        ``dragged_fraction`` since ``outside_before`` (G,) (the action's start)."""
        grown = self.outside_fractions(x_after) - np.asarray(outside_before)
        return tuple(int(g) for g in others if grown[g] > self.rules.dragged_fraction)

    def retrieved(self, x: np.ndarray, g: int) -> bool:
        inside = self.target_region.contains(x[self._slice(g)])
        s = self._slice(g)
        return float(self.areas[s][inside].sum()) > self.rules.target_fraction * float(
            self.garment_areas[g])

    def verdict(self, kind: ActionKind, *, target: int, outside_before: np.ndarray,
                x_after: np.ndarray, others: Iterable[int], touched_floor: bool) -> Verdict:
        """Judge a finished action on ``target`` (the grasped garment); ``others`` are the
        other garments still in the pile, ``touched_floor`` what :meth:`touches_floor` said
        during the motion."""
        moved_out = self.dragged_out(outside_before, x_after, others)
        if kind is ActionKind.RETRIEVE:
            if touched_floor:
                reason = OutcomeReason.TARGET_TOUCHED_FLOOR
            elif moved_out:
                reason = OutcomeReason.OTHERS_DRAGGED_OUT
            elif not self.retrieved(x_after, target):
                reason = OutcomeReason.TARGET_NOT_RETRIEVED
            else:
                reason = OutcomeReason.SUCCESS
            return Verdict(reason, moved_out)
        out_of_pile = self.outside_fractions(x_after)[target] > self.rules.placed_outside_fraction
        if touched_floor:
            reason = OutcomeReason.ADAPTATION_TOUCHED_FLOOR
        elif out_of_pile:
            reason = OutcomeReason.ADAPTATION_OUT_OF_PILE
        elif moved_out:
            reason = OutcomeReason.ADAPTATION_DRAGGED_OUT
        else:
            reason = OutcomeReason.SUCCESS
        return Verdict(reason, moved_out)


def support_relation(positions: Mapping[int, np.ndarray], areas: Mapping[int, np.ndarray],
                     config: SupportConfig, *,
                     contact_radius: Mapping[int, float] | None = None
                     ) -> dict[int, set[int]]:
    """Ground-truth support: garment a -> the garments resting on it.

    A particle of b lies on a when a particle of a is within ``max(radius, r_a + r_b)`` m of
    it horizontally and below it by less than ``gap + r_a + r_b`` m, with ``r`` a garment's
    mean contact radius (layers in contact keep ``r_a + r_b`` apart; 0 when not given). b
    rests on a when more than ``min_area`` m^2 of b's cloth lies on a.

    Args:
        positions: garment -> (V,3) particle positions, m.
        areas: garment -> (V,) rest area per particle, m^2.
        config: the scene's :class:`SupportConfig`.
        contact_radius: garment -> mean contact radius, m.
    """
    from scipy.spatial import cKDTree

    ids = sorted(int(g) for g in positions)
    pos = {g: np.asarray(positions[g], dtype=np.float64).reshape(-1, 3) for g in ids}
    area = {g: np.asarray(areas[g], dtype=np.float64).reshape(-1) for g in ids}
    for g in ids:
        if area[g].shape != (len(pos[g]),):
            raise ValueError(f"garment {g}: {len(pos[g])} positions but {area[g].shape} areas")
    radius = {g: float((contact_radius or {}).get(g, 0.0)) for g in ids}
    out: dict[int, set[int]] = {g: set() for g in ids}
    for a in ids:
        if len(pos[a]) == 0:
            continue
        tree = cKDTree(pos[a][:, :2])
        for b in ids:
            if a == b or len(pos[b]) == 0:
                continue
            contact = radius[a] + radius[b]
            reach = max(config.radius, contact)
            gap = config.gap + contact
            on = np.zeros(len(pos[b]), dtype=bool)
            for k, nbrs in enumerate(tree.query_ball_point(pos[b][:, :2], reach)):
                if nbrs:
                    dz = pos[b][k, 2] - pos[a][nbrs, 2]
                    on[k] = bool(np.any((dz > 0) & (dz < gap)))
            if area[b][on].sum() > config.min_area:
                out[a].add(b)
    return out
