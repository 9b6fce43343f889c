"""Evaluate retrieval policies on held-out garment piles: a paired comparison.

CLI::

    python -m affordance.evaluate --scene washer|sofa|basket|all --policy NAME [NAME ...]
        --episodes E --seed S [--checkpoints DIR] [--out renders/eval] [--garments K]
        [--resolution M] [--held-out-category NAME | --novel-shapes] [--figures]

Pile seeds. Episode ``i`` of a run with seed ``S`` evaluates pile ``10**6 + S*1000 + i``
(``--novel-shapes``: ``2*10**6 + S*1000 + i``), with ``0 <= S < 1000`` and ``E <= 1000``, so
runs of different seeds and the two blocks never share a pile. Training piles are not in
this window: data collection (:func:`affordance.collect.pile_seed`) hashes ``(seed, index)``
to 63-bit seeds, which land in the 2*10**6 evaluation seeds with probability
2*10**6 / 2**63 (about 2e-13) each, under 1e-6 for a million training piles; small integers
below 10**6 are left to ad-hoc and test piles. Every policy meets the same piles: a
pile is built once per episode, snapshotted, and restored before each policy, and each
policy's random stream for episode ``i`` is seeded by ``(S, scene, i)`` alone, so the order
of ``--policy`` names changes nothing.

Splits. Garment shapes are generated from the pile seed, so held-out pile seeds are new
piles *and* new garment shapes of the seen categories: the default split is already "novel
shapes". ``--novel-shapes`` evaluates a second disjoint block (and labels the report), so
its piles never coincide with the default ones. A "seen shapes" split (training garments in
new piles) cannot be drawn: the environment derives shapes from the pile seed.
``--held-out-category NAME`` (train on the other 8 categories, e.g. by collecting data with
``GarmentPileEnv(categories=...)``): evaluation piles are made of the held-out category only
(``GarmentPileEnv(categories=(NAME,))``, k garments of distinct shapes), so every retrieval
is of a garment of the unseen category.

Checkpoints (``--checkpoints DIR``), per scene and training stage (``online``: the final
modules; ``offline``: offline random-strategy data only, for ``offline`` and ``where2act``)::

    DIR/<scene>/<stage>/<module>.pt      or      DIR/<scene>/<stage>/<module>/{best,last}.pt

(the second is what ``python -m affordance.train --out DIR/<scene>/<stage>/<module>``
writes). Missing ones are reported in one line before any simulation starts.

Metrics per scene and policy: retrieval success rate (successes / attempts, the paper's
number; an attempt is a retrieval or a failed adaptation, which ends the episode like a
failed retrieval: otherwise a policy could escape a hard pile by throwing a garment out)
with a 95 % Wilson interval, garments retrieved per episode, piles cleared, adaptation
rounds per retrieval, failure reasons (retrievals and adaptations), the ``P_high``
threshold of each learned policy (calibrated, or the paper's 0.9 with
``--paper-threshold``), and the policy's decision time per step. Outputs (written
atomically) under ``--out``: ``results.json``, ``results.md`` and, with ``--figures``,
``figures/*.png``. Everything in ``results.json`` except ``timing`` is
deterministic for a fixed seed.
"""

from __future__ import annotations

import argparse
import dataclasses
import enum
import json
import math
import os
import pathlib
import sys
import time
import zlib
from collections import Counter
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from scenes.cli import ALL_SCENES
from scenes.config import (
    DEFAULT_ARCH,
    GARMENT_COUNT_RANGE,
    MIN_OBSERVATION_POINTS,
    OBSERVATION_POINTS,
    RESOLUTION_RANGE_M,
)
from taichi_garment.atomic import atomic_write_text

from .modules import PAPER_HIGH_THRESHOLD, AffordanceModel, ModuleKind
from .policy import (
    Action,
    ActionKind,
    AffordancePolicy,
    EnvAware,
    Policy,
    PolicyError,
    Stage,
    make_policy,
    policy_names,
    policy_spec,
    required_modules,
)

__all__ = [
    "EVAL_SEED_BASE",
    "SEEDS_PER_RUN",
    "EvalSplit",
    "EvalConfig",
    "EvalError",
    "eval_pile_seed",
    "wilson_interval",
    "checkpoint_candidates",
    "find_checkpoints",
    "evaluate",
    "summarise",
    "write_report",
    "format_table",
    "main",
]

FORMAT = "taichi-garment-eval"
FORMAT_VERSION = 1
# Evaluation piles: [10**6, 3*10**6); collection's hashed 63-bit seeds almost never land here.
EVAL_SEED_BASE = 10**6
SEEDS_PER_RUN = 1000
Z95 = 1.959963984540054  # the standard normal's 0.975 quantile
MAX_ROUNDS = 3  # the most adaptation rounds any registered policy runs per retrieval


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


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion; (0, 1) when ``n`` is 0. Unlike the
    normal approximation it stays inside [0, 1] and is not degenerate at 0/n and n/n."""
    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return (0.0, 1.0)
    p = successes / n
    z2 = z * z
    centre = (p + z2 / (2 * n)) / (1 + z2 / n)
    half = z * math.sqrt(p * (1 - p) / n + z2 / (4 * n * n)) / (1 + z2 / n)
    return (max(0.0, centre - half), min(1.0, centre + half))


@dataclasses.dataclass(frozen=True)
class EvalConfig:
    """One evaluation run.

    Attributes:
        scenes: scene names (``all`` expands to every registered scene).
        policies: registry names (see :func:`affordance.policy.policy_names`).
        episodes: piles per scene; seed: the run's seed (pile seeds, random streams).
        checkpoints: directory of the learned modules (see the module docstring).
        garments, resolution: pile size and garment edge length m (None: scene defaults).
        categories: restrict the garment categories (e.g. compact ones for smoke tests).
        held_out_category: evaluate on piles of this category only.
        novel_shapes: evaluate the second disjoint seed block.
        step_budget: actions per episode (None: (max adaptation rounds + 1) x the largest
            pile, so a policy that follows its rule is never cut short).
        num_points: observation size N.
        figures: write figures under ``out/figures``.
    """

    scenes: tuple[str, ...] = ("washer",)
    policies: tuple[str, ...] = ("full",)
    episodes: int = 10
    seed: int = 0
    checkpoints: str | None = None
    out: str = "renders/eval"
    garments: int | None = None
    resolution: float | None = None
    categories: tuple[str, ...] | None = None
    held_out_category: str | None = None
    novel_shapes: bool = False
    step_budget: int | None = None
    num_points: int = OBSERVATION_POINTS
    figures: bool = False
    arch: str = DEFAULT_ARCH
    stage: Stage | None = None  # every learned policy on this stage's modules
    paper_threshold: bool = False  # P_high at the paper's 0.9, not the calibrated threshold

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
        g_lo, g_hi = GARMENT_COUNT_RANGE
        if self.garments is not None and not g_lo <= self.garments <= g_hi:
            raise EvalError(f"garments must be in [{g_lo}, {g_hi}], got {self.garments}")
        r_lo, r_hi = RESOLUTION_RANGE_M
        if self.resolution is not None and not r_lo <= self.resolution <= r_hi:
            raise EvalError(f"resolution must be in [{r_lo:g}, {r_hi:g}] m, "
                            f"got {self.resolution}")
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


# --------------------------------------------------------------------------- checkpoints


def checkpoint_candidates(root: os.PathLike | str, scene: str, stage: Stage,
                          kind: ModuleKind) -> list[pathlib.Path]:
    base = pathlib.Path(root) / scene / stage.value
    return [base / f"{kind.value}.pt", base / kind.value / "best.pt",
            base / kind.value / "last.pt"]


def find_checkpoints(root: os.PathLike | str | None, scenes: Sequence[str],
                     policies: Sequence[str], stage_override: Stage | None = None,
                     ) -> dict[tuple[str, Stage, ModuleKind], pathlib.Path]:
    """The checkpoint file of every (scene, stage, module) the policies need; one
    :class:`EvalError` line naming everything missing. ``stage_override``: every learned
    policy uses that stage's modules."""
    need = required_modules(policies, stage_override)
    if not need:
        return {}
    users = {stage: sorted(p for p in policies if policy_spec(p).modules and
                           (stage_override or policy_spec(p).stage) is stage) for stage in need}
    if root is None:
        names = sorted({p for ps in users.values() for p in ps})
        raise EvalError(f"learned policies ({', '.join(names)}) need --checkpoints DIR")
    found, missing = {}, []
    for scene in scenes:
        for stage, kinds in need.items():
            for kind in sorted(kinds, key=lambda k: k.value):
                cands = checkpoint_candidates(root, scene, stage, kind)
                hit = next((c for c in cands if c.is_file()), None)
                if hit is None:
                    missing.append(f"{cands[0]} (or {kind.value}/best.pt, last.pt)")
                else:
                    found[(scene, stage, kind)] = hit
    if missing:
        names = sorted({p for ps in users.values() for p in ps})
        raise EvalError(f"missing checkpoints for {', '.join(names)}: {'; '.join(missing)}")
    return found


def _load_models(paths: Mapping[tuple[str, Stage, ModuleKind], pathlib.Path]
                 ) -> dict[tuple[str, Stage, ModuleKind], AffordanceModel]:
    from .checkpoint import CheckpointError, load_checkpoint

    models = {}
    for key, path in paths.items():
        try:
            models[key], _ = load_checkpoint(path, kind=key[2])
        except CheckpointError as e:
            raise EvalError(str(e)) from None
    return models


PolicyFactory = Callable[[str, str, np.random.Generator], Policy]


def checkpoint_factory(config: EvalConfig) -> PolicyFactory:
    """Build policies from ``config.checkpoints`` (models loaded once, shared by policies)."""
    models = _load_models(find_checkpoints(config.checkpoints, config.scenes, config.policies,
                                           config.stage))

    def factory(scene: str, name: str, rng: np.random.Generator) -> Policy:
        spec = policy_spec(name)
        stage = config.stage or spec.stage
        kw = {k.value: models[(scene, stage, k)] for k in spec.modules}
        threshold = PAPER_HIGH_THRESHOLD if config.paper_threshold else None
        return make_policy(name, rng=rng, scene=scene, p_high_threshold=threshold, **kw)

    return factory


# --------------------------------------------------------------------------- episodes


def _policy_rng(seed: int, scene: str, episode: int) -> np.random.Generator:
    # Seeded by (run seed, scene, episode) only: every policy gets the same stream.
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(scene.encode()),
                                                         episode]))


def _round(x: Sequence[float] | None, nd: int = 6) -> list[float] | None:
    return None if x is None else [round(float(v), nd) for v in x]


def _step_record(action: Action, outcome) -> dict[str, Any]:
    rec = action.to_dict()
    for k in ("point", "pick", "place"):
        if k in rec:
            rec[k] = _round(rec[k])
    if rec["p_high"] is not None:
        rec["p_high"] = round(rec["p_high"], 6)
    rec.update(
        success=bool(outcome.success),
        reason=outcome.reason.value,
        target=outcome.target,
        held=list(getattr(outcome, "held", ())),
        moved_out=list(outcome.moved_out),
        sim_time=round(float(outcome.sim_time), 6),
    )
    return rec


class EpisodeEnd(enum.Enum):
    CLEARED = "cleared"  # every garment retrieved
    RETRIEVAL_FAILED = "retrieval_failed"
    ADAPTATION_FAILED = "adaptation_failed"  # a pick-and-place the judge failed
    STEP_BUDGET = "step_budget"
    DIVERGED = "diverged"
    # Garments are left but the camera sees none of them (an adaptation moved them out of
    # view): no policy can act on an empty cloud.
    NOTHING_VISIBLE = "nothing_visible"


@dataclasses.dataclass
class _Capture:
    """Observations around the first adaptation of a figure episode (for heat maps)."""

    policy: AffordancePolicy
    before: Any = None
    after: Any = None


def run_episode(env, policy: Policy, capture: _Capture | None = None
                ) -> tuple[dict[str, Any], list[float]]:
    """Run ``policy`` until the environment's episode ends; the deterministic record and
    the decision times (s) per step."""
    obs = env.observe()
    steps, times = [], []
    if capture is not None:
        capture.before = obs
    blind = False
    while not env.done:
        if len(obs.points) == 0:
            blind = True
            break
        t0 = time.perf_counter()
        action = policy.act(obs)
        times.append(time.perf_counter() - t0)
        if action.kind is ActionKind.RETRIEVE:
            outcome = env.retrieve(np.asarray(action.point))
        else:
            outcome = env.pick_place(np.asarray(action.pick), np.asarray(action.place))
        steps.append(_step_record(action, outcome))
        if env.done and not getattr(env, "garments_left_ids", (1,)):
            break  # nothing left to observe
        obs = env.observe()
        if capture is not None and capture.after is None:
            if action.kind is ActionKind.PICK_PLACE:
                capture.after = obs
            else:
                capture.before = obs  # no adaptation yet: keep the latest pre-decision view
    retrieved = sum(1 for s in steps if s["kind"] == "retrieve" and s["success"])
    last = steps[-1] if steps else None
    if last is not None and last["reason"] == "diverged":
        end = EpisodeEnd.DIVERGED
    elif blind:
        end = EpisodeEnd.NOTHING_VISIBLE
    elif len(getattr(env, "garments_left_ids", (1,))) == 0:
        end = EpisodeEnd.CLEARED
    elif last is not None and last["kind"] == "retrieve" and not last["success"]:
        end = EpisodeEnd.RETRIEVAL_FAILED
    elif last is not None and _failed_adaptation(last):
        end = EpisodeEnd.ADAPTATION_FAILED
    else:
        end = EpisodeEnd.STEP_BUDGET
    return {"steps": steps, "retrieved": retrieved, "end": end.value}, times


def _failed_adaptation(step: Mapping[str, Any]) -> bool:
    from scenes.judge import OutcomeReason

    return step["kind"] == "pick_place" and OutcomeReason(step["reason"]).failed_adaptation


def summarise(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success rate (with its Wilson interval) and the other metrics over episodes.

    Attempts are retrievals and failed adaptations (each ends its episode): the success
    rate is successful retrievals over attempts."""
    retrievals = [s for e in episodes for s in e["steps"] if s["kind"] == "retrieve"]
    adaptations = [s for e in episodes for s in e["steps"] if s["kind"] == "pick_place"]
    failed_adaptations = [s for s in adaptations if _failed_adaptation(s)]
    attempts = retrievals + failed_adaptations
    n, k = len(attempts), sum(s["success"] for s in retrievals)
    lo, hi = wilson_interval(k, n)
    per_episode = [e["retrieved"] for e in episodes]
    rounds = Counter(str(s["rounds"]) for s in retrievals)
    return {
        "num_episodes": len(episodes),
        "attempts": n,
        "retrievals": len(retrievals),
        "failed_adaptations": len(failed_adaptations),
        "successes": k,
        "success_rate": (k / n) if n else None,
        "ci95": [round(lo, 6), round(hi, 6)],
        "garments_per_episode": float(np.mean(per_episode)) if per_episode else 0.0,
        "cleared": sum(e["end"] == EpisodeEnd.CLEARED.value for e in episodes),
        "ends": dict(sorted(Counter(e["end"] for e in episodes).items())),
        "failure_reasons": dict(sorted(Counter(s["reason"] for s in attempts
                                               if not s["success"]).items())),
        "adaptations": len(adaptations),
        "adaptations_per_retrieval": (len(adaptations) / len(retrievals)) if retrievals
        else None,
        "adaptation_failures": dict(sorted(Counter(s["reason"] for s in adaptations
                                                   if not s["success"]).items())),
        "rounds_before_retrieval": dict(sorted(rounds.items())),
    }


def _timing(times: Sequence[float]) -> dict[str, float | int]:
    t = np.asarray(times, dtype=np.float64)
    return {"steps": int(t.size),
            "decision_s_mean": float(t.mean()) if t.size else 0.0,
            "decision_s_median": float(np.median(t)) if t.size else 0.0,
            "decision_s_max": float(t.max()) if t.size else 0.0}


def _make_env(config: EvalConfig, scene: str):
    from scenes.config import get_scene
    from scenes.env import GarmentPileEnv

    budget = config.step_budget
    if budget is None:
        biggest = config.garments or get_scene(scene).num_garments[1]
        budget = (MAX_ROUNDS + 1) * biggest
    return GarmentPileEnv(scene, seed=config.pile_seeds()[0], garments=config.garments,
                          resolution=config.resolution, categories=config.env_categories,
                          arch=config.arch, num_points=config.num_points, step_budget=budget)


@dataclasses.dataclass
class EvalReport:
    config: EvalConfig
    results: dict[str, dict[str, dict[str, Any]]]  # scene -> policy -> summary + episodes
    timing: dict[str, dict[str, dict[str, Any]]]  # scene -> policy -> decision times
    heatmaps: dict[str, tuple[AffordancePolicy, Any, Any]]  # scene -> (policy, before, after)
    wall_time: float
    # scene -> piles whose seed gave no acceptable pile (replaced by the next seed)
    skipped: dict[str, list[dict[str, Any]]] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "seeds": {
                "scheme": f"pile seed = {self.config.split.seed_base} + seed*{SEEDS_PER_RUN} "
                          f"+ episode; training piles use 63-bit hashed seeds",
                "pile_seeds": {scene: sorted({e["pile_seed"] for r in res.values()
                                              for e in r["episodes"]})
                               for scene, res in self.results.items()},
                "skipped": self.skipped,
            },
            "results": self.results,
            "timing": {"wall_s": round(self.wall_time, 3), "per_policy": self.timing},
        }


def evaluate(config: EvalConfig, factory: PolicyFactory | None = None,
             progress: Callable[[str], None] | None = None) -> EvalReport:
    """Run every policy on the same ``config.episodes`` piles of every scene.

    ``factory(scene, name, rng)`` builds a policy (default: from ``config.checkpoints``;
    tests pass untrained models this way). Checkpoints are checked before any simulation.
    """
    factory = factory or checkpoint_factory(config)
    start = time.perf_counter()
    results: dict[str, dict[str, dict[str, Any]]] = {}
    timing: dict[str, dict[str, dict[str, Any]]] = {}
    heatmaps: dict[str, tuple[AffordancePolicy, Any, Any]] = {}
    skipped: dict[str, list[dict[str, Any]]] = {}
    seeds = config.pile_seeds()
    for scene in config.scenes:
        env = _make_env(config, scene)
        policies = {name: factory(scene, name, _policy_rng(config.seed, scene, 0))
                    for name in config.policies}
        for p in policies.values():
            if isinstance(p, EnvAware):
                p.bind(env)
        # Heat maps come from the first learned policy with all three modules (else the
        # first learned one): the before/after-adaptation figure needs pick and place.
        learned = [n for n, p in policies.items() if isinstance(p, AffordancePolicy)]
        full = [n for n in learned if policies[n].pick is not None and
                policies[n].place is not None]
        figure_policy = (full or learned or [None])[0] if config.figures else None
        episodes: dict[str, list] = {name: [] for name in policies}
        times: dict[str, list[float]] = {name: [] for name in policies}
        skipped[scene] = []
        for i, pile_seed in enumerate(_built_piles(config, env, skipped[scene], progress)):
            snap = env.snapshot()
            for name, policy in policies.items():
                env.restore(snap)  # the first policy too: all start from the restored state
                policy.reset(_policy_rng(config.seed, scene, i))
                capture = _Capture(policy) if i == 0 and name == figure_policy else None
                record, t = run_episode(env, policy, capture)
                record = {"episode": i, "pile_seed": pile_seed, **record}
                episodes[name].append(record)
                times[name].extend(t)
                if capture is not None:
                    heatmaps[scene] = (policy, capture.before, capture.after)
                if progress:
                    progress(f"{scene} episode {i + 1}/{len(seeds)} (pile {pile_seed}) {name}: "
                             f"{record['retrieved']} retrieved, {record['end']}")
        results[scene] = {name: {**summarise(eps), **_threshold(policies[name]),
                                 "episodes": eps}
                          for name, eps in episodes.items()}
        timing[scene] = {name: _timing(t) for name, t in times.items()}
    return EvalReport(config, results, timing, heatmaps, time.perf_counter() - start, skipped)


def _threshold(policy) -> dict[str, Any]:
    """The P_high threshold a learned policy used, and where it came from."""
    if not isinstance(policy, AffordancePolicy):
        return {}
    return {"p_high_threshold": round(policy.p_high_threshold, 6),
            "p_high_threshold_source": policy.threshold_source}


def _built_piles(config: EvalConfig, env, skipped: list[dict[str, Any]],
                 progress: Callable[[str], None] | None):
    """Reset ``env`` to ``config.episodes`` piles in turn, yielding each pile seed.

    Seeds come in order from the run's block; one whose pile cannot be built (PileError:
    no acceptable pile in the generator's attempts) is recorded in ``skipped`` and the next
    seed of the block takes its place, the same for every policy (the comparison stays
    paired)."""
    from scenes.pile import PileError

    built, k = 0, 0
    while built < config.episodes:
        if k >= SEEDS_PER_RUN:
            raise EvalError(f"only {built} of {config.episodes} piles could be built from "
                            f"the {SEEDS_PER_RUN} seeds of run seed {config.seed}")
        seed = eval_pile_seed(config.seed, k, config.split)
        k += 1
        try:
            env.reset(seed=seed)
        except PileError as e:
            skipped.append({"pile_seed": seed, "reason": str(e)})
            if progress:
                progress(f"pile {seed} skipped: {e}")
            continue
        built += 1
        yield seed


# --------------------------------------------------------------------------- reports


def _rate(s: Mapping[str, Any]) -> str:
    if s["success_rate"] is None:
        return "n/a"
    lo, hi = s["ci95"]
    return f"{s['success_rate']:.3f} [{lo:.3f}, {hi:.3f}]"


_COLUMNS = ("scene", "policy", "success [95% CI]", "succ/att", "garments/ep", "cleared",
            "adapt/retr", "decision s", "failures (retrieval and adaptation)")


def _rows(report: EvalReport) -> list[list[str]]:
    rows = []
    for scene, per in report.results.items():
        for name, s in per.items():
            t = report.timing[scene][name]
            fails = ", ".join(f"{k} {v}" for k, v in s["failure_reasons"].items()) or "-"
            apr = s["adaptations_per_retrieval"]
            rows.append([scene, name, _rate(s), f"{s['successes']}/{s['attempts']}",
                         f"{s['garments_per_episode']:.2f}", f"{s['cleared']}/{s['num_episodes']}",
                         "n/a" if apr is None else f"{apr:.2f}",
                         f"{t['decision_s_mean']:.3f}", fails])
    return rows


def format_table(report: EvalReport) -> str:
    rows = [list(_COLUMNS)] + _rows(report)
    widths = [max(len(r[c]) for r in rows) for c in range(len(_COLUMNS))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _markdown(report: EvalReport) -> str:
    c = report.config
    head = [
        "# Retrieval evaluation",
        "",
        f"EvalSplit `{c.split.value}`, {c.episodes} episode(s) per scene, seed {c.seed}; "
        f"pile seeds {c.pile_seeds()[0]}..{c.pile_seeds()[-1]} (training piles use 63-bit "
        "hashed seeds). Every policy ran on the same piles.",
        "Success rate = successful retrievals / attempts (retrievals and failed "
        "adaptations, each of which ends its episode), 95 % Wilson interval; "
        "decision s = the policy's mean time per step.",
        "",
    ]
    if c.held_out_category:
        head.insert(3, f"Piles of the held-out category `{c.held_out_category}` only.")
    for scene, skipped in report.skipped.items():
        if skipped:
            seeds = ", ".join(str(x["pile_seed"]) for x in skipped)
            head.insert(-1, f"{scene}: {len(skipped)} seed(s) gave no acceptable pile and were "
                            f"replaced by the next ones: {seeds}.")
    rows = [list(_COLUMNS)] + _rows(report)
    table = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(_COLUMNS)]
    table += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(head + table) + "\n"


def write_report(report: EvalReport, out: os.PathLike | str) -> dict[str, pathlib.Path]:
    """``results.json`` and ``results.md`` (and figures if configured) under ``out``."""
    out = pathlib.Path(out)
    paths = {"json": out / "results.json", "markdown": out / "results.md"}
    atomic_write_text(paths["json"],
                      json.dumps(report.to_dict(), indent=1, sort_keys=True) + "\n")
    atomic_write_text(paths["markdown"], _markdown(report))
    if report.config.figures:
        from .figures import make_figures

        for k, p in make_figures(report, out / "figures").items():
            paths[f"figure:{k}"] = p
    return paths


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    from scenes.cli import (
        CommandParser,
        add_arch_argument,
        add_categories_argument,
        add_garments_argument,
        add_num_points_argument,
        add_out_argument,
        add_resolution_argument,
        add_scene_argument,
        add_seed_argument,
        field_default,
    )
    from taichi_garment.validation import int_range

    def default(name: str):
        return field_default(EvalConfig, name)

    p = CommandParser(
        prog="python -m affordance.evaluate",
        description="Evaluate retrieval policies on held-out garment piles (paired: every "
                    "policy meets the same piles). Pile seed of episode i: 10**6 + S*1000 + i "
                    "(novel shapes: 2*10**6 + ...); training piles use 63-bit hashed seeds.")
    add_scene_argument(p, multiple=True, required=False, default=list(default("scenes")))
    p.add_argument("--policy", nargs="+", required=True, metavar="NAME",
                   help=f"one or more of: {', '.join(policy_names())}")
    p.add_argument("--episodes", type=int_range(1, SEEDS_PER_RUN), default=default("episodes"),
                   help="piles per scene (default %(default)s)")
    add_seed_argument(p, default=default("seed"), hi=EVAL_SEED_BASE // SEEDS_PER_RUN - 1,
                      help="run seed S in [0, 1000) (default %(default)s)")
    p.add_argument("--checkpoints", metavar="DIR",
                   help="DIR/<scene>/<online|offline>/<module>.pt (or <module>/best.pt)")
    add_out_argument(p, default=default("out"), help="output folder")
    add_garments_argument(p)
    add_resolution_argument(p)
    add_categories_argument(p, help="restrict the garment categories, e.g. tshirt,scarf")
    split = p.add_mutually_exclusive_group()
    split.add_argument("--held-out-category", metavar="NAME",
                       help="evaluate on piles of this (unseen) category only")
    split.add_argument("--novel-shapes", action="store_true",
                       help="the second disjoint block of held-out pile seeds")
    p.add_argument("--step-budget", type=int_range(1),
                   help="actions per episode (default: 4 x the largest pile)")
    add_num_points_argument(p, default=default("num_points"))
    p.add_argument("--figures", action="store_true", help="write figures under OUT/figures")
    add_arch_argument(p)
    p.add_argument("--stage", choices=[st.value for st in Stage],
                   help="every learned policy on this stage's modules (e.g. offline, for "
                        "runs without the online stage; default: each policy's own)")
    p.add_argument("--paper-threshold", action="store_true",
                   help=f"P_high at the paper's fixed {PAPER_HIGH_THRESHOLD} instead of each "
                        "retrieval checkpoint's calibrated threshold")
    p.add_argument("--quiet", action="store_true", help="no per-episode progress lines")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import parse_command_line
    from scenes.pile import PileError

    a, status = parse_command_line(_parser(), argv)
    if a is None:
        return status
    try:
        config = EvalConfig(
            scenes=tuple(a.scene), policies=tuple(a.policy), episodes=a.episodes, seed=a.seed,
            checkpoints=a.checkpoints, out=str(a.out), garments=a.garments,
            resolution=a.resolution,
            categories=tuple(a.categories) if a.categories else None,
            held_out_category=a.held_out_category, novel_shapes=a.novel_shapes,
            step_budget=a.step_budget, num_points=a.num_points, figures=a.figures,
            arch=a.arch, stage=a.stage, paper_threshold=a.paper_threshold)
        factory = checkpoint_factory(config)  # fail on missing checkpoints before simulating
        progress = None if a.quiet else (lambda m: print(m, file=sys.stderr, flush=True))
        report = evaluate(config, factory, progress)
        paths = write_report(report, config.out)
    except (EvalError, PolicyError, ValueError, PileError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(format_table(report))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
