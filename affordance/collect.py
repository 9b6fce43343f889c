"""Offline data collection by the paper's random strategy, in parallel and resumable.

CLI::

    python -m affordance.collect --scene washer|sofa|basket --out DIR --piles P
        [--retrievals-per-pile R] [--pick-place-per-pile Q] [--workers W]
        [--backend local|ray] [--address ADDR] [--seed S] [--garments K]
        [--resolution M | --resolution-scale X] [--no-chain] [--place-checkpoint PLACE.pt]

For pile ``i`` of ``P`` the pile seed is :func:`pile_seed` ``(seed, i)``. The pile is built
(``env.reset``), observed and snapshotted; then ``R`` random visible points are each tried
as a retrieval and ``Q`` random (pick, place) pairs of cloud points as pick-and-place, every
action from that same snapshot (restored first). The samples of one pile are thus dense
counterfactual labels of one identical state. Retrieval samples are labelled by the
outcome; pick-and-place samples keep the cloud after the action (``points_after``) and are
written unlabelled (255): their margin-rule label needs a trained retrieval model.

Snapshot chain (default; ``--no-chain`` turns it off): evaluation retrieves from piles of
k, k-1, ..., 1 garments, so retrieval data must cover them too. After the ``R`` retrievals
from a pile, the state after its first successful retrieval (the pile one garment smaller)
is observed and ``R`` more random retrievals are tried from it, and so on until a level
has no success or no garment is left.

Pick pass (``--place-checkpoint PLACE.pt``, with ``--retrievals-per-pile 0``): the paper's
pick label executes a pick with the place module's best place for it. Once a place module
is trained, this second pass tries ``Q`` random visible pick points per pile, each placed at
the argmax of the place module's map for that pick, and writes them to ``DIR/pick``
(``meta["place_source"] = "place_module"``); ``affordance.train --module pick --data
DIR/pick --retrieval-checkpoint ...`` labels them by the margin rule.

Output::

    DIR/retrieval/   manifest.json + shards (affordance.data format, retrieval samples)
    DIR/adaptation/  the same for random pick-and-place samples (only with Q > 0)
    DIR/pick/        pick-and-places placed by the place module (the pick pass)
    DIR/skipped.json piles that gave no samples of a kind (pile never settled, every
                     action diverged, every try raised), so that a resumed run does not
                     redo them, and the exceptions of failed tries ("failures")
    DIR/collect.lock held (flock) while a run writes: a second run into DIR fails at once

``--piles P`` counts accepted piles: a pile that gives no samples (rejected by the pile
generator, nothing in view, or a task that raised on all of its
:data:`~affordance.collect_job.PILE_TRIES` tries) is passed over and the next seed of the
stream takes its place, so a run (or a rerun) ends with ``P`` piles on disk; the summary
reports the piles replaced.

Parallelism: the unit of work is one pile. Workers (``--workers`` spawn-context processes,
or Ray tasks with ``--backend ray``) each hold one Taichi runtime and return the samples;
this process is the only writer and writes each finished pile as one shard per kind
(atomically, by :class:`~affordance.data.ShardWriter`). A pile is therefore on disk
entirely or not at all, and resuming (rerun the same command) skips the piles in the
manifests: an interrupted run loses at most the piles in flight and never duplicates a
sample. Every random draw is seeded by the pile, so the samples do not depend on the number
of workers, the backend, or the order in which piles finish.

The parts: :mod:`affordance.collect_config` (the run's settings), :mod:`affordance.collect_job`
(one pile, in a worker), :mod:`affordance.collect_backends` (the workers),
:mod:`affordance.collect_sink` (the one writer); this module plans and runs a collection and
is its CLI.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import pathlib
import sys
import time
from collections.abc import Callable, Sequence

from .collect_backends import run_piles
from .collect_config import Backend, CollectConfig, CollectError
from .collect_job import PileJob, PileResult, pile_seed
from .collect_sink import SKIPPED, Sink, check_collect_out
from .data import DataError, SampleKind

__all__ = [
    "Backend",
    "CollectConfig",
    "CollectError",
    "CollectStats",
    "PileJob",
    "PilePlan",
    "PileResult",
    "pile_seed",
    "check_collect_out",
    "plan",
    "collect",
    "main",
]

SEED_STREAM_FACTOR = 4  # at most piles * this + 16 seeds are tried to get --piles accepted


# --------------------------------------------------------------------------- a run


@dataclasses.dataclass
class CollectStats:
    """What a run did. ``attempts`` counts executed actions (retrieval and pick-place)."""

    out: pathlib.Path
    piles_total: int
    piles_already_done: int = 0
    piles_done: int = 0
    piles_skipped: int = 0
    attempts: int = 0
    retrievals: int = 0
    successes: int = 0
    pick_places: int = 0
    reasons: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    dropped: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    levels: collections.Counter = dataclasses.field(default_factory=collections.Counter)
    wall_time: float = 0.0
    stopped_early: bool = False
    # seeds of the stream passed over so far (no samples: replaced by later seeds)
    rejected_seeds: list[int] = dataclasses.field(default_factory=list)
    failed_tries: int = 0  # tries of a pile that raised (retried; see skipped.json)
    exhausted: bool = False  # the stream's seeds ran out before --piles were accepted

    def add(self, res: PileResult) -> None:
        self.piles_done += 1
        self.piles_skipped += bool(res.skipped)
        self.failed_tries += len(res.failures)
        self.attempts += res.attempts
        self.retrievals += len(res.retrieval)
        self.successes += res.successes
        self.pick_places += len(res.adaptation)
        self.reasons.update(res.reasons)
        self.dropped.update(res.dropped)
        self.levels.update(res.levels)

    @property
    def attempts_per_s(self) -> float:
        return self.attempts / self.wall_time if self.wall_time > 0 else 0.0

    @property
    def success_ratio(self) -> float:
        return self.successes / self.retrievals if self.retrievals else float("nan")

    def summary(self) -> str:
        ratio = f"{self.success_ratio:.1%}" if self.retrievals else "n/a"
        sizes = ", ".join(f"{k} garments {n}" for k, n in sorted(self.levels.items(),
                                                                  reverse=True))
        rejected = (f"; {len(self.rejected_seeds)} rejected pile(s) in all, replaced by later "
                    "seeds" if self.rejected_seeds else "")
        failed = (f"; {self.failed_tries} failed tries retried (see {SKIPPED})"
                  if self.failed_tries else "")
        return (f"{self.piles_done} piles collected ({self.piles_skipped} gave no samples, "
                f"{self.piles_already_done} already on disk{rejected}{failed}) into "
                f"{self.out}: "
                f"{self.retrievals} retrievals ({self.successes} successes, {ratio}"
                f"{'; ' + sizes if sizes else ''}), "
                f"{self.pick_places} pick-and-places, "
                f"{self.attempts} attempts in {self.wall_time:.1f} s "
                f"({self.attempts_per_s:.2f} attempts/s)")


@dataclasses.dataclass
class PilePlan:
    """What a (resumed) run still has to do to reach ``cfg.piles`` accepted piles.

    Attributes:
        jobs: piles to collect (each asks only for the kinds not on disk).
        already: accepted piles complete on disk.
        rejected: seeds of the stream passed over: piles that gave no samples (rejected by
            the pile generator, nothing visible, every try failed); later seeds replace them.
        exhausted: the stream's seeds ran out before enough piles were accepted.
    """

    jobs: list[PileJob]
    already: int
    rejected: list[int]
    exhausted: bool = False


def plan(cfg: CollectConfig, sink: Sink | None = None) -> PilePlan:
    """Walk the run's seed stream (pile ``i``: :func:`pile_seed` ``(seed, i)``) until the
    accepted piles on disk plus the jobs planned make ``cfg.piles``; a rejected pile is
    replaced by the next seed, so ``--piles`` counts accepted piles."""
    done = {k: sink.done(k) for k in cfg.kinds} if sink else {k: set() for k in cfg.kinds}
    rejected_piles = sink.rejected() if sink else set()
    out = PilePlan([], 0, [])
    limit = cfg.piles * SEED_STREAM_FACTOR + 16
    for i in range(limit):
        if out.already + len(out.jobs) >= cfg.piles:
            break
        s = pile_seed(cfg.seed, i)
        if (cfg.scene, s) in rejected_piles:
            out.rejected.append(s)
            continue
        need = {k for k in cfg.kinds if (cfg.scene, s) not in done[k]}
        if not need:
            out.already += 1
            continue
        out.jobs.append(PileJob(
            scene=cfg.scene, index=i, pile_seed=s,
            retrievals=cfg.retrievals_per_pile if SampleKind.RETRIEVAL in need else 0,
            pick_places=cfg.pick_place_per_pile if SampleKind.ADAPTATION in need else 0,
            garments=cfg.garments, resolution=cfg.resolution,
            resolution_scale=cfg.resolution_scale, categories=cfg.categories,
            num_points=cfg.num_points, arch=cfg.arch, chain=cfg.chain,
            place_checkpoint=cfg.place_checkpoint))
    else:
        out.exhausted = out.already + len(out.jobs) < cfg.piles
    return out


def collect(cfg: CollectConfig, on_pile: Callable[[PileResult], None] | None = None
            ) -> CollectStats:
    """Run (or resume) a collection until ``cfg.piles`` piles are accepted (a rejected pile
    is replaced by the next seed of the stream, in rounds); returns its
    :class:`CollectStats`. ``on_pile`` is called after each pile is on disk. A second run
    into the same folder fails (:class:`CollectError`) while this one holds its lock."""
    from tqdm import tqdm

    start = time.perf_counter()
    sink = Sink(cfg)
    stats = CollectStats(pathlib.Path(cfg.out), cfg.piles)
    budget = cfg.max_piles
    bar = None
    try:
        first = True
        while True:
            todo = plan(cfg, sink)
            if first:
                stats.piles_already_done, first = todo.already, False
            stats.rejected_seeds, stats.exhausted = list(todo.rejected), todo.exhausted
            jobs = todo.jobs
            if not jobs:
                break
            if budget is not None:
                if budget <= 0:
                    stats.stopped_early = True
                    break
                if len(jobs) > budget:
                    jobs, stats.stopped_early = jobs[:budget], True
                budget -= len(jobs)
            if bar is None:
                bar = tqdm(total=len(jobs), unit="pile", desc=f"collect {cfg.scene}",
                           disable=not cfg.progress, dynamic_ncols=True)
            else:  # a round of replacements for rejected piles
                bar.total += len(jobs)
                bar.refresh()
            results = run_piles(cfg, jobs)
            try:
                for res in results:
                    sink.write(res)
                    sink.record_failures(res)
                    stats.add(res)
                    stats.wall_time = time.perf_counter() - start
                    bar.update(1)
                    bar.set_postfix(attempts_per_s=f"{stats.attempts_per_s:.2f}",
                                    success=f"{stats.successes}/{stats.retrievals}")
                    if on_pile is not None:
                        on_pile(res)
            finally:
                close = getattr(results, "close", None)
                if close is not None:
                    close()  # stop the pool / cancel Ray tasks of piles not written
            if stats.stopped_early:
                break
    finally:
        if bar is not None:
            bar.close()
        sink.close()
        stats.wall_time = time.perf_counter() - start
    return stats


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
        return field_default(CollectConfig, name)

    p = CommandParser(
        prog="python -m affordance.collect",
        description="Collect retrieval / pick-and-place samples by the random strategy "
                    "(resumable: rerun the same command to continue).")
    add_scene_argument(p)
    add_out_argument(p, required=True,
                     help="output folder (OUT/retrieval, OUT/adaptation are written)")
    p.add_argument("--piles", type=int_range(1), required=True,
                   help="accepted piles in the run (a rejected pile is replaced by the next "
                        "seed)")
    p.add_argument("--retrievals-per-pile", type=int_range(0),
                   default=default("retrievals_per_pile"),
                   help="random retrievals per pile (default %(default)s)")
    p.add_argument("--pick-place-per-pile", type=int_range(0),
                   default=default("pick_place_per_pile"),
                   help="random pick-and-places per pile (default %(default)s)")
    p.add_argument("--workers", type=int_range(0), default=default("workers"),
                   help="parallel workers; 0: every core / every Ray CPU (default %(default)s)")
    p.add_argument("--backend", default=default("backend").value,
                   choices=[b.value for b in Backend])
    p.add_argument("--address", help="Ray cluster address (default: start a local Ray)")
    add_seed_argument(p, default=default("seed"),
                      help="run seed >= 0; pile i's seed derives from (seed, i) "
                           "(default %(default)s)")
    add_garments_argument(p)
    add_resolution_argument(p)
    add_categories_argument(p)
    add_num_points_argument(p, default=default("num_points"))
    add_arch_argument(p)
    p.add_argument("--threads-per-worker", type=int_range(1), help="Taichi CPU threads per "
                   "worker (default: cores / workers; 1 on Ray)")
    p.add_argument("--max-piles", type=int_range(1), help="stop after this many new piles")
    p.add_argument("--no-chain", action="store_true",
                   help="retrievals from the full pile only (default: also from each smaller "
                        "pile reached by a successful retrieval)")
    p.add_argument("--place-checkpoint", metavar="PLACE.pt",
                   help="the pick pass: random picks placed at this place module's best "
                        "point, written to OUT/pick (needs --retrievals-per-pile 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def config_from_args(a: argparse.Namespace) -> CollectConfig:
    return CollectConfig(
        scene=a.scene, out=str(a.out), piles=a.piles,
        retrievals_per_pile=a.retrievals_per_pile,
        pick_place_per_pile=a.pick_place_per_pile, workers=a.workers or None,
        backend=a.backend, address=a.address, seed=a.seed, garments=a.garments,
        resolution=a.resolution, resolution_scale=a.resolution_scale,
        categories=tuple(a.categories) if a.categories else None,
        num_points=a.num_points, arch=a.arch, threads_per_worker=a.threads_per_worker,
        max_piles=a.max_piles, chain=not a.no_chain, place_checkpoint=a.place_checkpoint,
        progress=not a.no_progress)


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import parse_command_line

    a, status = parse_command_line(_parser(), argv)
    if a is None:
        return status
    try:
        cfg = config_from_args(a)
        check_collect_out(cfg)  # before any pile is built
        stats = collect(cfg)
    except (CollectError, DataError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: the piles written so far are kept; rerun to resume",
              file=sys.stderr)
        return 130
    print(stats.summary())
    if stats.stopped_early:
        print(f"stopped after --max-piles {cfg.max_piles}; rerun to collect the rest")
    if stats.exhausted:
        print(f"warning: fewer than --piles {cfg.piles} accepted piles: the run's seed stream "
              "ran out (too many rejected piles)", file=sys.stderr)
    for kind in cfg.kinds:
        print(f"  {cfg.dir_name(kind)}: {pathlib.Path(cfg.out) / cfg.dir_name(kind)}")
    return 0


if __name__ == "__main__":
    # Run the imported module's main, not this __main__ copy: one copy of this module's
    # classes per run. (What the workers unpickle, jobs and functions, lives in
    # affordance.collect_job and collect_backends and is found by that name in every process.)
    from affordance.collect import main as _main

    raise SystemExit(_main())
