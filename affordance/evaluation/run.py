"""The paired evaluation loop: every policy on the same piles of every scene."""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
import time
from collections.abc import Callable, Mapping
from typing import Any

from taichi_garment.progress import COMPILE_NOTE, kernels_cached

from ..collect_job import init_pool_worker
from ..policy import AffordancePolicy, EnvAware, Policy
from ..progress import Progress
from .checkpoints import PolicyFactory, checkpoint_factory, find_checkpoints
from .config import MAX_ROUNDS, SEEDS_PER_RUN, EvalConfig, EvalError, eval_pile_seed
from .episodes import Capture, policy_rng, run_episode
from .journal import EpisodeJournal, PileEpisodes, policy_fingerprints
from .report import EvalReport
from .stats import summarise
from .stats import timing as decision_timing

__all__ = ["PileTask", "evaluate", "figure_policy"]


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



@dataclasses.dataclass(frozen=True)
class PileTask:
    """One evaluation pile for a worker: build it, run every policy on it."""

    config: EvalConfig
    scene: str
    index: int
    policies: dict[str, str]  # the policies to run, name -> fingerprint


class _SceneRunner:
    """One scene's environment and policies in one process (the parent or a worker)."""

    def __init__(self, config: EvalConfig, scene: str, factory: PolicyFactory) -> None:
        self.config, self.scene = config, scene
        self.env = _make_env(config, scene)  # starts Taichi
        self.policies = {name: factory(scene, name, policy_rng(config.seed, scene, 0))
                         for name in config.policies}
        for p in self.policies.values():
            if isinstance(p, EnvAware):
                p.bind(self.env)
        self.figure_policy = figure_policy(self.policies) if config.figures else None

    def run(self, index: int, policies: Mapping[str, str]) -> PileEpisodes:
        """Build pile ``index`` and run ``policies`` (name -> fingerprint) on it."""
        from scenes.pile import PileError

        seed = eval_pile_seed(self.config.seed, index, self.config.split)
        pile = PileEpisodes(self.scene, index, seed)
        try:
            self.env.reset(seed=seed)
        except PileError as e:
            pile.skipped = str(e)
            return pile
        snap = self.env.snapshot()
        for name, key in policies.items():
            policy = self.policies[name]
            self.env.restore(snap)  # the first policy too: all start from the restored state
            # Seeded by the pile's place in the seed block, not by the order piles finish.
            policy.reset(policy_rng(self.config.seed, self.scene, index))
            capture = Capture(policy) if name == self.figure_policy else None
            pile.episodes[name], pile.times[name] = run_episode(self.env, policy, capture)
            pile.policies[name] = key
            if capture is not None:
                pile.capture, pile.capture_policy = (capture.before, capture.after), key
        return pile


def figure_policy(policies: Mapping[str, Policy]) -> str | None:
    """The policy whose affordances the heat maps show: the first learned one with all
    three modules (the before/after-adaptation figure needs pick and place), else the
    first learned one."""
    learned = [n for n, p in policies.items() if isinstance(p, AffordancePolicy)]
    full = [n for n in learned if policies[n].pick is not None and
            policies[n].place is not None]
    return (full or learned or [None])[0]


_RUNNERS: dict[str, _SceneRunner] = {}  # a pool worker's runner per scene


def _run_pile_in_worker(task: PileTask) -> PileEpisodes:
    if task.scene not in _RUNNERS:
        _RUNNERS[task.scene] = _SceneRunner(task.config, task.scene,
                                            checkpoint_factory(task.config))
    return _RUNNERS[task.scene].run(task.index, task.policies)


def evaluate(config: EvalConfig, factory: PolicyFactory | None = None,
             progress: Callable[[str], None] | None = None,
             journal: EpisodeJournal | None = None) -> EvalReport:
    """Run every policy on the same ``config.episodes`` piles of every scene.

    ``factory(scene, name, rng)`` builds a policy (default: from ``config.checkpoints``;
    tests pass untrained models this way, and then every pile runs in this process).
    Checkpoints are checked before any simulation. With ``config.workers`` > 1 the piles
    run in that many spawned processes; the results are the same as in one (each pile is
    seeded by its place in the seed block alone). ``journal``: where finished piles are
    kept, and found again after an interruption.
    """
    in_process = factory is not None or config.workers == 1
    found = None
    if factory is None:
        found = find_checkpoints(config.checkpoints, config.scenes, config.policies,
                                 config.stage)
        factory = checkpoint_factory(config, found)
    start = time.perf_counter()
    if config.journal_only:
        done = journal.read() if journal is not None else None
        if done is None:
            where = journal.path if journal is not None else "(none given)"
            raise EvalError(f"no journal of an evaluation with these pile settings at {where}")
    else:
        done = journal.open() if journal is not None else {}
    tracker = Progress(len(config.scenes) * config.episodes)
    results: dict[str, dict[str, dict[str, Any]]] = {}
    timing: dict[str, dict[str, dict[str, Any]]] = {}
    heatmaps: dict[str, tuple[AffordancePolicy, Any, Any]] = {}
    skipped: dict[str, list[dict[str, Any]]] = {}
    pool = None if in_process else _LazyPool(config)
    try:
        for scene in config.scenes:
            run = None
            if in_process:
                runner = None

                def run(index: int, policies: Mapping[str, str], scene=scene) -> PileEpisodes:
                    nonlocal runner
                    if runner is None:
                        runner = _SceneRunner(config, scene, factory)
                        if progress is not None and not kernels_cached():
                            progress(COMPILE_NOTE)
                    return runner.run(index, policies)

            keys = policy_fingerprints(config, found, scene)
            piles = _scene_piles(config, scene, keys, done, journal, tracker, progress,
                                 run=run, pool=pool)
            built = [p for p in piles if p.skipped is None]
            skipped[scene] = [{"pile_seed": p.pile_seed, "reason": p.skipped}
                              for p in piles if p.skipped is not None]
            policies = {name: factory(scene, name, policy_rng(config.seed, scene, 0))
                        for name in config.policies}
            episodes = {name: [{"episode": i, "pile_seed": p.pile_seed, **p.episodes[name]}
                               for i, p in enumerate(built)] for name in config.policies}
            times = {name: [t for p in built for t in p.times[name]]
                     for name in config.policies}
            results[scene] = {name: {**summarise(eps), **_threshold(policies[name]),
                                     "episodes": eps}
                              for name, eps in episodes.items()}
            timing[scene] = {name: decision_timing(t) for name, t in times.items()}
            name = figure_policy(policies) if config.figures else None
            if name is not None and built[0].capture is not None:
                heatmaps[scene] = (policies[name], *built[0].capture)
        if pool is not None:
            pool.close()
    finally:
        if pool is not None:  # an error or Ctrl-C: stop the piles still running
            pool.terminate()
    return EvalReport(config, results, timing, heatmaps, time.perf_counter() - start, skipped)


class _LazyPool:
    """``config.workers`` spawned processes, started by the first pile that needs one: a
    report made from the journal alone starts none."""

    def __init__(self, config: EvalConfig) -> None:
        self.config = config
        self._pool = None

    def submit(self, task: PileTask):
        """The AsyncResult of ``task`` run in a worker."""
        if self._pool is None:
            threads = max(1, (os.cpu_count() or 1) // self.config.workers)
            # spawn: a forked child would inherit the parent's Taichi runtime and torch
            # threads.
            self._pool = multiprocessing.get_context("spawn").Pool(
                self.config.workers, initializer=init_pool_worker,
                initargs=(self.config.arch, threads, True, False))
        return self._pool.apply_async(_run_pile_in_worker, (task,))

    def close(self) -> None:
        if self._pool is not None:
            self._pool.close()

    def terminate(self) -> None:
        if self._pool is not None:
            self._pool.terminate()
            self._pool.join()


def _scene_piles(config: EvalConfig, scene: str, keys: Mapping[str, str],
                 done: Mapping[tuple[str, int], PileEpisodes],
                 journal: EpisodeJournal | None, tracker: Progress,
                 progress: Callable[[str], None] | None, *,
                 run: Callable[[int, Mapping[str, str]], PileEpisodes] | None = None,
                 pool: _LazyPool | None = None) -> list[PileEpisodes]:
    """The scene's piles, in seed-block order, up to its ``config.episodes``-th built one,
    each with every policy of ``keys`` (name -> fingerprint) run on it.

    Seeds are tried in block order; one whose pile cannot be built is recorded and the
    next seed takes its place, the same for every policy (the comparison stays paired).
    What ``done`` holds (the journal) is not run again: a pile in it runs only the
    policies it lacks (``config.journal_only``: none runs; the piles end before the first
    one the journal lacks for some policy). In a pool, at most ``config.workers`` piles
    run at once and no seed is started that the run could not need."""
    piles: dict[int, PileEpisodes] = {}
    running: list = []  # multiprocessing AsyncResults
    next_index = 0

    def built_below() -> int:
        return sum(1 for i, p in piles.items() if i < next_index and p.skipped is None)

    def finished(pile: PileEpisodes, fresh: bool) -> None:
        if pile.index in earlier:
            pile = earlier.pop(pile.index).merged(pile)
        piles[pile.index] = pile
        if fresh and journal is not None:
            # Whatever else the journal holds of this pile (other policies') stays there.
            raw = done.get((scene, pile.index))
            journal.add(pile if raw is None else raw.merged(pile))
        if pile.skipped is not None:
            if progress and fresh:
                progress(f"pile {pile.pile_seed} skipped: {pile.skipped}")
            return
        message = "; ".join(f"{name}: {e['retrieved']} retrieved, {e['end']}"
                            for name, e in pile.episodes.items())
        line = tracker.step(f"{scene} pile {pile.pile_seed}{'' if fresh else ' (journal)'}: "
                            f"{message}")
        if progress:
            progress(line)

    earlier: dict[int, PileEpisodes] = {}  # journal piles some policies still have to run on
    while True:
        while next_index < SEEDS_PER_RUN and built_below() + len(running) < config.episodes:
            index = next_index
            next_index += 1
            todo = dict(keys)
            if (scene, index) in done:
                pile = done[(scene, index)].keep(keys)
                todo = {n: k for n, k in keys.items() if n not in pile.episodes}
                if pile.skipped is not None or not todo:
                    finished(pile, fresh=False)
                    continue
                earlier[index] = pile
            if config.journal_only:
                break  # the journal's piles end here (and nothing runs)
            if pool is None:
                finished(run(index, todo), fresh=True)
            else:
                running.append(pool.submit(PileTask(config, scene, index, todo)))
        if not running:
            break
        ready = [r for r in running if r.ready()]
        if not ready:
            time.sleep(0.2)  # a pile takes minutes; polling costs nothing
        for result in ready:
            running.remove(result)
            finished(result.get(), fresh=True)  # a worker's exception is raised here
    built = sorted((p for p in piles.values() if p.skipped is None), key=lambda p: p.index)
    if config.journal_only and not built:
        raise EvalError(f"the journal holds no {scene} pile that every policy has run on")
    if len(built) < config.episodes and not config.journal_only:
        raise EvalError(f"only {len(built)} of {config.episodes} piles could be built from "
                        f"the {SEEDS_PER_RUN} seeds of run seed {config.seed}")
    last = built[min(config.episodes, len(built)) - 1].index
    return [piles[i] for i in sorted(piles) if i <= last]


def _threshold(policy) -> dict[str, Any]:
    """The P_high threshold a learned policy used, and where it came from."""
    if not isinstance(policy, AffordancePolicy):
        return {}
    return {"p_high_threshold": round(policy.p_high_threshold, 6),
            "p_high_threshold_source": policy.threshold_source}
