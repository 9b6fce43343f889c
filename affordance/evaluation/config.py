"""An evaluation run's settings and its pile-seed scheme (see :mod:`affordance.evaluate`)."""

from __future__ import annotations

import dataclasses
import enum
from typing import Any

from scenes.cli import ALL_SCENES
from scenes.config import (
    DEFAULT_ARCH,
    MIN_OBSERVATION_POINTS,
    OBSERVATION_POINTS,
    pile_settings_problem,
)

from ..policy import PolicyError, Stage, policy_spec

__all__ = ["EVAL_SEED_BASE", "SEEDS_PER_RUN", "MAX_ROUNDS", "EvalError", "EvalSplit",
           "EvalConfig", "eval_pile_seed"]

# Evaluation piles: [10**6, 3*10**6); collection's hashed 63-bit seeds almost never land here.
EVAL_SEED_BASE = 10**6
SEEDS_PER_RUN = 1000
MAX_ROUNDS = 3  # the most adaptation rounds any registered policy runs per retrieval
MAX_WORKERS = 256


class EvalError(RuntimeError):
    """An evaluation that cannot run (bad arguments, missing checkpoints)."""


class EvalSplit(enum.Enum):
    HELD_OUT = "held_out"  # new piles (and, procedurally, new shapes) of the seen categories
    NOVEL_SHAPES = "novel_shapes"  # a second disjoint block of held-out piles
    HELD_OUT_CATEGORY = "held_out_category"  # piles of the unseen category only

    @property
    def seed_base(self) -> int:
        return 2 * EVAL_SEED_BASE if self is EvalSplit.NOVEL_SHAPES else EVAL_SEED_BASE


def eval_pile_seed(seed: int, episode: int, split: EvalSplit = EvalSplit.HELD_OUT) -> int:
    """Pile seed of ``episode`` in a run seeded ``seed``: ``base + seed*1000 + episode``,
    with ``base`` 10**6 (2*10**6 for novel shapes): clear of the hashed training seeds."""
    if not 0 <= seed < EVAL_SEED_BASE // SEEDS_PER_RUN:
        raise EvalError(f"seed must be in [0, {EVAL_SEED_BASE // SEEDS_PER_RUN}), got {seed}")
    if not 0 <= episode < SEEDS_PER_RUN:
        raise EvalError(f"episode must be in [0, {SEEDS_PER_RUN}), got {episode}")
    return EvalSplit(split).seed_base + seed * SEEDS_PER_RUN + episode



@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One evaluation run.

    Attributes:
        scenes: scene names (``all`` expands to every registered scene).
        policies: registry names (see :func:`affordance.policy.policy_names`).
        episodes: piles per scene; seed: the run's seed (pile seeds, random streams).
        checkpoints: directory of the learned modules (see the module docstring; None:
            the bundled ``checkpoints/`` of the checkout).
        garments, resolution: pile size and garment edge length m (None: scene defaults).
        resolution_scale: each category's default edge length times this (None: the
            scene's); not with ``resolution``.
        categories: restrict the garment categories (e.g. compact ones for smoke tests).
        held_out_category: evaluate on piles of this category only.
        novel_shapes: evaluate the second disjoint seed block.
        step_budget: actions per episode (None: (max adaptation rounds + 1) x the largest
            pile, so a policy that follows its rule is never cut short).
        num_points: observation size N.
        figures: write figures under ``out/figures``.
        workers: piles run at once, each in its own process (1: in this one); the
            results do not depend on it.
        journal_only: run no pile; report on the first piles of the seed block that the
            run's journal already holds for every policy (an interim report of a run
            under way or interrupted: fewer than ``episodes`` piles where it is not done).
    """

    scenes: tuple[str, ...] = ("washer",)
    policies: tuple[str, ...] = ("full",)
    episodes: int = 10
    seed: int = 0
    checkpoints: str | None = None
    out: str = "renders/eval"
    garments: int | None = None
    resolution: float | None = None
    resolution_scale: float | None = None
    categories: tuple[str, ...] | None = None
    held_out_category: str | None = None
    novel_shapes: bool = False
    step_budget: int | None = None
    num_points: int = OBSERVATION_POINTS
    figures: bool = False
    arch: str = DEFAULT_ARCH
    stage: Stage | None = None  # every learned policy on this stage's modules
    paper_threshold: bool = False  # P_high at the paper's 0.9, not the calibrated threshold
    workers: int = 1
    journal_only: bool = False

    def __post_init__(self) -> None:
        from scenes.config import scene_names
        from taichi_garment.garments import GarmentCategory

        set_ = object.__setattr__
        scenes = tuple(str(s).strip().lower() for s in self.scenes)
        valid = scene_names()
        if ALL_SCENES in scenes:
            scenes = valid
        for s in scenes:
            if s not in valid:
                raise EvalError(f"unknown scene {s!r}; valid: {', '.join(valid)}, all")
        set_(self, "scenes", tuple(dict.fromkeys(scenes)))
        if not self.policies:
            raise EvalError("give at least one policy")
        try:
            set_(self, "policies", tuple(dict.fromkeys(policy_spec(p).name
                                                       for p in self.policies)))
        except PolicyError as e:
            raise EvalError(str(e)) from None
        if not 1 <= self.episodes <= SEEDS_PER_RUN:
            raise EvalError(f"episodes must be in [1, {SEEDS_PER_RUN}], got {self.episodes}")
        eval_pile_seed(self.seed, 0)  # validates the seed
        problem = pile_settings_problem(garments=self.garments, resolution=self.resolution,
                                        resolution_scale=self.resolution_scale)
        if problem:
            raise EvalError(problem)
        if not 1 <= self.workers <= MAX_WORKERS:
            raise EvalError(f"workers must be in [1, {MAX_WORKERS}], got {self.workers}")
        if self.step_budget is not None and self.step_budget < 1:
            raise EvalError(f"step budget must be >= 1, got {self.step_budget}")
        if self.num_points < MIN_OBSERVATION_POINTS:
            raise EvalError(f"num_points must be >= {MIN_OBSERVATION_POINTS}, "
                            f"got {self.num_points}")
        if self.stage is not None:
            try:
                set_(self, "stage", Stage(self.stage))
            except ValueError:
                valid = ", ".join(st.value for st in Stage)
                raise EvalError(f"unknown stage {self.stage!r}; valid: {valid}") from None

        def category(c: str) -> str:
            try:
                return GarmentCategory.parse(c).value
            except ValueError as e:
                raise EvalError(str(e)) from None

        if self.categories is not None:
            set_(self, "categories", tuple(category(c) for c in self.categories))
            if not self.categories:
                raise EvalError("categories must not be empty")
        if self.held_out_category is not None:
            set_(self, "held_out_category", category(self.held_out_category))
            if self.categories is not None:
                raise EvalError("--held-out-category and --categories exclude each other")
            if self.novel_shapes:
                raise EvalError("--held-out-category and --novel-shapes exclude each other")

    @property
    def split(self) -> EvalSplit:
        if self.held_out_category is not None:
            return EvalSplit.HELD_OUT_CATEGORY
        return EvalSplit.NOVEL_SHAPES if self.novel_shapes else EvalSplit.HELD_OUT

    @property
    def env_categories(self) -> tuple[str, ...] | None:
        if self.held_out_category is not None:
            return (self.held_out_category,)
        return self.categories

    def pile_seeds(self) -> list[int]:
        return [eval_pile_seed(self.seed, i, self.split) for i in range(self.episodes)]

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(split=self.split.value, scenes=list(self.scenes), policies=list(self.policies),
                 stage=None if self.stage is None else self.stage.value)
        d.pop("out")  # where a report is written is not part of what it reports
        return d
