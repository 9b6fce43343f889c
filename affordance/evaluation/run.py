"""The paired evaluation loop: every policy on the same piles of every scene."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

from taichi_garment.progress import COMPILE_NOTE, kernels_cached

from ..policy import AffordancePolicy, EnvAware
from ..progress import Progress
from .checkpoints import PolicyFactory, checkpoint_factory
from .config import MAX_ROUNDS, SEEDS_PER_RUN, EvalConfig, EvalError, eval_pile_seed
from .episodes import Capture, policy_rng, run_episode
from .report import EvalReport
from .stats import summarise
from .stats import timing as decision_timing

__all__ = ["evaluate"]


def _make_env(config: EvalConfig, scene: str):
    from scenes.config import get_scene
    from scenes.env import GarmentPileEnv

    budget = config.step_budget
    if budget is None:
        biggest = config.garments or get_scene(scene).num_garments[1]
        budget = (MAX_ROUNDS + 1) * biggest
    return GarmentPileEnv(scene, seed=config.pile_seeds()[0], garments=config.garments,
                          resolution=config.resolution,
                          resolution_scale=config.resolution_scale,
                          categories=config.env_categories,
                          arch=config.arch, num_points=config.num_points, step_budget=budget)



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
    # One unit per (scene, episode, policy): the report line of each carries total and ETA.
    tracker = Progress(len(config.scenes) * config.episodes * len(config.policies))
    for scene in config.scenes:
        env = _make_env(config, scene)  # starts Taichi
        if progress is not None and not kernels_cached():
            progress(COMPILE_NOTE)
        policies = {name: factory(scene, name, policy_rng(config.seed, scene, 0))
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
                policy.reset(policy_rng(config.seed, scene, i))
                capture = Capture(policy) if i == 0 and name == figure_policy else None
                record, t = run_episode(env, policy, capture)
                record = {"episode": i, "pile_seed": pile_seed, **record}
                episodes[name].append(record)
                times[name].extend(t)
                if capture is not None:
                    heatmaps[scene] = (policy, capture.before, capture.after)
                if progress:
                    progress(tracker.step(
                             f"{scene} episode {i + 1}/{len(seeds)} (pile {pile_seed}) {name}: "
                             f"{record['retrieved']} retrieved, {record['end']}"))
                else:
                    tracker.step()
        results[scene] = {name: {**summarise(eps), **_threshold(policies[name]),
                                 "episodes": eps}
                          for name, eps in episodes.items()}
        timing[scene] = {name: decision_timing(t) for name, t in times.items()}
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
