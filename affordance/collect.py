"""Offline data collection by the paper's random strategy, in parallel and resumable.

CLI::

    python -m affordance.collect --scene washer|sofa|basket --out DIR --piles P
        [--retrievals-per-pile R] [--pick-place-per-pile Q] [--workers W]
        [--backend local|ray] [--address ADDR] [--seed S] [--garments K] [--resolution M]
        [--no-chain] [--place-checkpoint PLACE.pt]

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
generator, nothing in view, or a task that raised on all of its :data:`PILE_TRIES` tries) is
passed over and the next seed of the stream takes its place, so a run (or a rerun) ends
with ``P`` piles on disk; the summary reports the piles replaced.

Parallelism: the unit of work is one pile. Workers (``--workers`` spawn-context processes,
or Ray tasks with ``--backend ray``) each hold one Taichi runtime and return the samples;
this process is the only writer and writes each finished pile as one shard per kind
(atomically, by :class:`~affordance.data.ShardWriter`). A pile is therefore on disk
entirely or not at all, and resuming (rerun the same command) skips the piles in the
manifests: an interrupted run loses at most the piles in flight and never duplicates a
sample. Every random draw is seeded by the pile, so the samples do not depend on the number
of workers, the backend, or the order in which piles finish.
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import enum
import json
import multiprocessing
import os
import pathlib
import sys
import time
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from scenes.config import (
    DEFAULT_ARCH,
    GARMENT_COUNT_RANGE,
    MIN_OBSERVATION_POINTS,
    OBSERVATION_POINTS,
    RESOLUTION_RANGE_M,
)
from taichi_garment.atomic import atomic_write_text

from .data import (
    MANIFEST,
    AdaptationSample,
    DataError,
    PlaceSource,
    RetrievalSample,
    SampleKind,
    ShardWriter,
    read_manifest,
)

__all__ = [
    "Backend",
    "CollectConfig",
    "CollectError",
    "CollectStats",
    "PileJob",
    "PilePlan",
    "PileResult",
    "pile_seed",
    "action_rng",
    "sample_retrieval_indices",
    "sample_pick_place_indices",
    "check_collect_out",
    "collect_pile",
    "collect_pile_retried",
    "plan",
    "collect",
    "main",
]

SKIPPED = "skipped.json"
LOCK = "collect.lock"
PILE_TRIES = 3  # tries of a pile whose task raises, before it is given up (and replaced)
SEED_STREAM_FACTOR = 4  # at most piles * this + 16 seeds are tried to get --piles accepted
SKIPPED_FORMAT = "taichi-garment-collect-skipped"
RAY_HINT = 'the ray backend needs Ray: pip install "taichi-garment[ray]"'
# ShardWriter's own size trigger is disabled (shards are cut per pile, see _Sink.write).
_NO_AUTO_FLUSH = 1 << 40
# Separate random streams per action kind: redoing only the pick-and-place samples of a
# pile (its retrieval shard made it to disk, its adaptation shard did not) draws the same
# pairs as a run that did both.
_STREAM = {SampleKind.RETRIEVAL: 1, SampleKind.ADAPTATION: 2}
_PICK_PASS_STREAM = 3  # the pick pass's random picks


class CollectError(ValueError):
    """Unusable collection input (unknown scene, bad sizes, a dataset of other settings)."""


class Backend(enum.Enum):
    LOCAL = "local"  # spawn-context processes on this machine (or this process, W = 1)
    RAY = "ray"  # Ray tasks, on a local instance or the cluster at --address


def _scene_names() -> tuple[str, ...]:
    from scenes.config import scene_names

    return scene_names()


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """One collection run. ``workers`` None: every core (local) or every Ray CPU (ray).
    ``max_piles`` stops after that many new piles (a bounded session; rerun to go on)."""

    scene: str
    out: str
    piles: int
    retrievals_per_pile: int = 10
    pick_place_per_pile: int = 0
    workers: int | None = 1
    backend: Backend = Backend.LOCAL
    address: str | None = None
    seed: int = 0
    garments: int | None = None
    resolution: float | None = None
    categories: tuple[str, ...] | None = None
    num_points: int = OBSERVATION_POINTS
    arch: str = DEFAULT_ARCH
    threads_per_worker: int | None = None  # None: cores / workers
    max_piles: int | None = None
    chain: bool = True  # retrievals also from the smaller piles after a success
    place_checkpoint: str | None = None  # the pick pass: places from this place module
    progress: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "backend", Backend(self.backend))
        names = _scene_names()
        if self.scene not in names:
            raise CollectError(f"unknown scene {self.scene!r}; valid scenes: {', '.join(names)}")
        if not self.out:
            raise CollectError("no output directory given")
        if self.piles < 1:
            raise CollectError(f"--piles must be >= 1, got {self.piles}")
        if self.retrievals_per_pile < 0 or self.pick_place_per_pile < 0:
            raise CollectError("actions per pile must be >= 0")
        if self.retrievals_per_pile + self.pick_place_per_pile == 0:
            raise CollectError("nothing to collect: give --retrievals-per-pile or "
                               "--pick-place-per-pile > 0")
        if self.workers is not None and self.workers < 1:
            raise CollectError(f"--workers must be >= 1, got {self.workers}")
        if self.address is not None and self.backend is not Backend.RAY:
            raise CollectError("--address is for --backend ray")
        if self.seed < 0:
            raise CollectError(f"--seed must be >= 0, got {self.seed}")
        g_lo, g_hi = GARMENT_COUNT_RANGE
        if self.garments is not None and not g_lo <= self.garments <= g_hi:
            raise CollectError(f"--garments must be in [{g_lo}, {g_hi}], got {self.garments}")
        r_lo, r_hi = RESOLUTION_RANGE_M
        if self.resolution is not None and not r_lo <= self.resolution <= r_hi:
            raise CollectError(f"--resolution must be in [{r_lo:g}, {r_hi:g}] m, "
                               f"got {self.resolution}")
        if self.categories is not None:
            from taichi_garment.garments import GarmentCategory

            cats = tuple(str(c) for c in self.categories)
            try:
                set_(self, "categories", tuple(GarmentCategory.parse(c).value for c in cats))
            except ValueError:
                valid = ", ".join(c.value for c in GarmentCategory)
                raise CollectError(f"unknown category in {cats}; valid: {valid}") from None
        if self.num_points < MIN_OBSERVATION_POINTS:
            raise CollectError(f"--num-points must be >= {MIN_OBSERVATION_POINTS}, "
                               f"got {self.num_points}")
        if self.threads_per_worker is not None and self.threads_per_worker < 1:
            raise CollectError("--threads-per-worker must be >= 1")
        if self.max_piles is not None and self.max_piles < 1:
            raise CollectError(f"--max-piles must be >= 1, got {self.max_piles}")
        if self.place_checkpoint is not None:
            if self.retrievals_per_pile or not self.pick_place_per_pile:
                raise CollectError("the pick pass (--place-checkpoint) collects "
                                   "pick-and-places only: give --retrievals-per-pile 0 and "
                                   "--pick-place-per-pile > 0")
            if not pathlib.Path(self.place_checkpoint).is_file():
                raise CollectError(f"{self.place_checkpoint}: no such place checkpoint")

    @property
    def pick_pass(self) -> bool:
        return self.place_checkpoint is not None

    def dir_name(self, kind: SampleKind) -> str:
        """The subdirectory of ``out`` that holds ``kind`` samples."""
        if kind is SampleKind.ADAPTATION and self.pick_pass:
            return "pick"
        return kind.value

    @property
    def kinds(self) -> tuple[SampleKind, ...]:
        return tuple(k for k, n in ((SampleKind.RETRIEVAL, self.retrievals_per_pile),
                                    (SampleKind.ADAPTATION, self.pick_place_per_pile)) if n)

    def sample_settings(self) -> dict[str, Any]:
        """What determines the samples of a pile (a resumed run must match them)."""
        return {"seed": self.seed, "garments": self.garments, "resolution": self.resolution,
                "categories": list(self.categories) if self.categories else None,
                "num_points": self.num_points,
                "retrievals_per_pile": self.retrievals_per_pile,
                "pick_place_per_pile": self.pick_place_per_pile, "chain": self.chain,
                "place_checkpoint": _file_id(self.place_checkpoint)}


def _file_id(path: str | None) -> str | None:
    """A checkpoint's path and content hash: the pick pass's samples depend on its weights."""
    if path is None:
        return None
    import zlib

    return f"{path} crc32 {zlib.crc32(pathlib.Path(path).read_bytes()):08x}"


# --------------------------------------------------------------------------- sampling


def pile_seed(seed: int, index: int) -> int:
    """The seed of pile ``index`` of a run seeded ``seed``: a hash of both (63-bit), so
    runs of different seeds draw unrelated piles (no ``seed + index`` overlaps)."""
    if seed < 0 or index < 0:
        raise ValueError(f"seed and index must be >= 0, got {seed}, {index}")
    state = np.random.SeedSequence([int(seed), int(index)]).generate_state(1, np.uint64)
    return int(state[0] >> np.uint64(1))


def action_rng(pile: int, kind: SampleKind, pick_pass: bool = False) -> np.random.Generator:
    """The generator of pile ``pile``'s ``kind`` actions (independent of everything else;
    the pick pass has its own stream)."""
    stream = _PICK_PASS_STREAM if pick_pass else _STREAM[SampleKind(kind)]
    return np.random.default_rng([int(pile), stream])


def _visible(points: np.ndarray) -> np.ndarray:
    """Indices of the distinct points of a cloud: a padded observation repeats points, and
    a repeated one would be drawn more often than the others."""
    _, first = np.unique(np.asarray(points), axis=0, return_index=True)
    return np.sort(first)


def sample_retrieval_indices(points: np.ndarray, n: int, rng: np.random.Generator
                             ) -> np.ndarray:
    """``n`` cloud indices of distinct visible points (without replacement while there are
    enough; with replacement past that)."""
    cand = _visible(points)
    if len(cand) == 0 or n <= 0:
        return np.zeros(0, dtype=np.int64)
    return rng.choice(cand, size=n, replace=n > len(cand)).astype(np.int64)


def sample_pick_place_indices(points: np.ndarray, n: int, rng: np.random.Generator
                              ) -> np.ndarray:
    """``(n, 2)`` (pick, place) cloud indices, two different visible points each."""
    cand = _visible(points)
    if len(cand) < 2 or n <= 0:
        return np.zeros((0, 2), dtype=np.int64)
    pick = rng.choice(cand, size=n)
    # Place: uniform over the other candidates (shift by 1..len-1 positions).
    pos = np.searchsorted(cand, pick)
    place = cand[(pos + rng.integers(1, len(cand), size=n)) % len(cand)]
    return np.stack([pick, place], axis=1).astype(np.int64)


# --------------------------------------------------------------------------- one pile


@dataclasses.dataclass(frozen=True)
class PileJob:
    """Everything a worker needs for one pile (plain data: it crosses process bounds)."""

    scene: str
    index: int
    pile_seed: int
    retrievals: int
    pick_places: int
    garments: int | None
    resolution: float | None
    categories: tuple[str, ...] | None
    num_points: int
    arch: str = DEFAULT_ARCH
    threads: int | None = None
    chain: bool = True
    place_checkpoint: str | None = None


@dataclasses.dataclass
class PileResult:
    job: PileJob
    retrieval: list[RetrievalSample]
    adaptation: list[AdaptationSample]
    reasons: dict[str, int]  # retrieval outcome reasons ("success" included)
    dropped: dict[str, int]  # actions not written, by why ("diverged", "empty_after")
    skipped: str = ""  # why the pile gave nothing ("" if it was built)
    wall_time: float = 0.0
    levels: dict[int, int] = dataclasses.field(default_factory=dict)  # garments -> retrievals
    failures: list[str] = dataclasses.field(default_factory=list)  # exceptions of failed tries

    @property
    def attempts(self) -> int:
        return len(self.retrieval) + len(self.adaptation) + sum(self.dropped.values())

    @property
    def successes(self) -> int:
        return sum(s.label for s in self.retrieval)


_ENVS: dict[tuple, Any] = {}  # one env per settings, per worker process


def _init_runtime(arch: str, threads: int | None) -> None:
    import taichi_garment as tg
    from taichi_garment.progress import note_first_compile

    tg.ensure_init(arch, num_threads=threads)
    note_first_compile()  # each worker that finds no compiled kernel says so


def _init_pool_worker(arch: str, threads: int | None) -> None:
    import signal

    # Ctrl-C reaches the whole process group: let the parent alone handle it (it stops the
    # pool), instead of every worker dying with its own traceback.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    _init_runtime(arch, threads)


def _env_for(job: PileJob):
    from scenes.env import GarmentPileEnv

    key = (job.scene, job.garments, job.resolution, job.categories, job.num_points)
    if key not in _ENVS:
        _init_runtime(job.arch, job.threads)
        _ENVS[key] = GarmentPileEnv(job.scene, garments=job.garments,
                                    resolution=job.resolution, categories=job.categories,
                                    arch=job.arch, num_points=job.num_points)
    return _ENVS[key]


_PLACE_MODELS: dict[str, Any] = {}  # one place module per checkpoint, per worker process


def _place_model(path: str, threads: int | None):
    if path not in _PLACE_MODELS:
        import torch

        from .checkpoint import load_checkpoint
        from .modules import ModuleKind

        torch.set_num_threads(threads or 1)  # a worker's share of the cores, as Taichi's
        _PLACE_MODELS[path], _ = load_checkpoint(path, kind=ModuleKind.PLACE)
    return _PLACE_MODELS[path]


def _best_place(model, points: np.ndarray, pick: int) -> int:
    """The argmax of the place module's map for the pick at cloud index ``pick``."""
    import torch

    with torch.no_grad():
        scores = model(torch.from_numpy(points)[None], torch.tensor([pick]))[0]
    return int(torch.argmax(scores))


def _samples_common(job: PileJob, obs, pts: np.ndarray) -> dict[str, Any]:
    return dict(points=pts, garment_ids=obs.garment_ids, categories=obs.categories,
                scene=job.scene, pile_seed=job.pile_seed)


def _collect_retrievals(env, job: PileJob, obs, res: PileResult,
                        reasons: collections.Counter, dropped: collections.Counter) -> None:
    """``job.retrievals`` random retrievals from the current pile and, with ``job.chain``,
    from each smaller pile reached by a successful one (a snapshot chain)."""
    from scenes.env import OutcomeReason

    rng = action_rng(job.pile_seed, SampleKind.RETRIEVAL)
    snap = env.snapshot()
    pts = np.asarray(obs.points, dtype=np.float32)
    while True:
        common = _samples_common(job, obs, pts)
        smaller = None  # the state after this level's first successful retrieval
        for i in sample_retrieval_indices(pts, job.retrievals, rng):
            env.restore(snap)
            out = env.retrieve(pts[i])
            if out.reason is OutcomeReason.DIVERGED:
                dropped["diverged"] += 1  # a simulator failure says nothing about the point
                continue
            reasons[out.reason.value] += 1
            res.levels[obs.garments_left] = res.levels.get(obs.garments_left, 0) + 1
            res.retrieval.append(RetrievalSample(
                **common, action_point=pts[i], action_index=int(i), label=int(out.success),
                reason="" if out.success else out.reason.value))
            if out.success and smaller is None and env.garments_left:
                smaller = env.snapshot()
        if not job.chain or smaller is None:
            return
        snap = smaller
        env.restore(snap)
        obs = env.observe()
        pts = np.asarray(obs.points, dtype=np.float32)
        if len(_visible(pts)) < 2:
            return  # the smaller pile is out of view


def _collect_pick_places(env, job: PileJob, snap, obs, res: PileResult,
                         dropped: collections.Counter) -> None:
    """``job.pick_places`` pick-and-places from the snapshot: random (pick, place) pairs,
    or, in the pick pass, random picks placed at the place module's best point."""
    from scenes.env import OutcomeReason

    pts = np.asarray(obs.points, dtype=np.float32)
    common = _samples_common(job, obs, pts)
    if job.place_checkpoint is None:
        pairs = sample_pick_place_indices(pts, job.pick_places,
                                          action_rng(job.pile_seed, SampleKind.ADAPTATION))
    else:
        model = _place_model(job.place_checkpoint, job.threads)
        picks = sample_retrieval_indices(
            pts, job.pick_places, action_rng(job.pile_seed, SampleKind.ADAPTATION, True))
        pairs = [(int(i), _best_place(model, pts, int(i))) for i in picks]
    for i, j in pairs:
        env.restore(snap)
        out = env.pick_place(pts[i], pts[j])
        if out.reason is OutcomeReason.DIVERGED:
            dropped["diverged"] += 1
            continue
        after = np.asarray(env.observe().points, dtype=np.float32)
        if after.shape != pts.shape or not np.isfinite(after).all():
            dropped["empty_after"] += 1  # nothing left in view to score afterwards
            continue
        res.adaptation.append(AdaptationSample(
            **common, pick_point=pts[i], place_point=pts[j], pick_index=int(i),
            place_index=int(j), points_after=after,
            reason="" if out.success else out.reason.value))


def collect_pile(job: PileJob) -> PileResult:
    """Build pile ``job.pile_seed`` and try its random actions, each from one snapshot
    (retrievals also from the smaller piles of the snapshot chain)."""
    from scenes.pile import PileError

    start = time.perf_counter()
    env = _env_for(job)
    res = PileResult(job, [], [], {}, {})
    try:
        obs = env.reset(seed=job.pile_seed)
    except PileError as e:
        res.skipped = f"pile: {e}"
        res.wall_time = time.perf_counter() - start
        return res
    if len(_visible(np.asarray(obs.points))) < 2:
        res.skipped = "no visible garment points"
        res.wall_time = time.perf_counter() - start
        return res
    snap = env.snapshot()
    reasons: collections.Counter = collections.Counter()
    dropped: collections.Counter = collections.Counter()
    if job.retrievals:
        _collect_retrievals(env, job, obs, res, reasons, dropped)
    if job.pick_places:
        _collect_pick_places(env, job, snap, obs, res, dropped)
    res.reasons, res.dropped = dict(reasons), dict(dropped)
    res.wall_time = time.perf_counter() - start
    return res


def collect_pile_retried(job: PileJob) -> PileResult:
    """:func:`collect_pile`, tried up to :data:`PILE_TRIES` times: an exception (a simulator
    or worker fault, not a rejected pile) is recorded in the result's ``failures`` and the
    pile tried again in a fresh environment; after the last try the pile is given up
    (``skipped``), so one pile that always fails neither stops the run nor a rerun."""
    failures = []
    for _ in range(PILE_TRIES):
        try:
            res = collect_pile(job)
            res.failures = failures
            return res
        except Exception as e:  # noqa: BLE001 - any fault of one pile is that pile's
            failures.append(f"{type(e).__name__}: {e}")
            _drop_env(job)  # its state is suspect: the next try builds a new one
    res = PileResult(job, [], [], {}, {}, skipped=f"failed {PILE_TRIES} times: "
                                                  f"{failures[-1]}")
    res.failures = failures
    return res


def _drop_env(job: PileJob) -> None:
    key = (job.scene, job.garments, job.resolution, job.categories, job.num_points)
    _ENVS.pop(key, None)


# --------------------------------------------------------------------------- backends


def _run_in_process(jobs: Sequence[PileJob]) -> Iterator[PileResult]:
    for job in jobs:
        yield collect_pile_retried(job)


def _run_pool(jobs: Sequence[PileJob], workers: int) -> Iterator[PileResult]:
    ctx = multiprocessing.get_context("spawn")  # fork would copy a live Taichi runtime
    pool = ctx.Pool(min(workers, len(jobs)), initializer=_init_pool_worker,
                    initargs=(jobs[0].arch, jobs[0].threads))
    try:
        # chunksize 1: a worker holds one pile at a time, so an interruption loses at most
        # one pile per worker.
        yield from pool.imap_unordered(collect_pile_retried, jobs, chunksize=1)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


def _ray_init(address: str | None):
    try:
        import ray
    except ImportError:
        raise CollectError(RAY_HINT) from None
    if not ray.is_initialized():  # a caller may have started (or joined) one already
        try:
            ray.init(address=address, include_dashboard=False, log_to_driver=False)
        except Exception as e:  # Ray raises many types (ConnectionError, ValueError, ...)
            where = f"the Ray cluster at {address}" if address else "a local Ray instance"
            raise CollectError(f"could not start or join {where}: {e}") from None
    return ray


def _run_ray(jobs: Sequence[PileJob], workers: int, address: str | None
             ) -> Iterator[PileResult]:
    ray = _ray_init(address)
    # Exceptions are retried inside the task (collect_pile_retried); max_retries covers a
    # worker process that dies.
    task = ray.remote(num_cpus=1, max_retries=PILE_TRIES - 1)(collect_pile_retried)
    todo, running = list(jobs), []
    try:
        while todo or running:
            # At most ``workers`` in flight: piles finish, and are written, in step.
            while todo and len(running) < workers:
                running.append(task.remote(todo.pop(0)))
            done, running = ray.wait(running, num_returns=1)
            yield ray.get(done[0])
    finally:
        for ref in running:
            ray.cancel(ref, force=True)


def _ray_cpus(address: str | None) -> int:
    ray = _ray_init(address)
    return max(1, int(ray.cluster_resources().get("CPU", 1)))


# --------------------------------------------------------------------------- writing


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


def check_collect_out(cfg: CollectConfig) -> pathlib.Path:
    """The output folder, refused (one :class:`CollectError` line) when it is a file, cannot
    be written, or holds files that are not an earlier collection's (a resumed run adds to
    one; it must not mix into other files)."""
    from taichi_garment.validation import CliError, check_output_dir

    out = pathlib.Path(cfg.out)
    try:
        check_output_dir(out, marker=SKIPPED)
    except CliError as e:
        ours = out.is_dir() and ((out / LOCK).is_file() or any(
            (out / name / MANIFEST).is_file() for name in ("retrieval", "adaptation", "pick")))
        if not ours:
            raise CollectError(str(e)) from None
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise CollectError(f"--out {out}: no permission to write there")
    return out


class _Sink:
    """The only writer: one ShardWriter per sample kind plus the skipped-piles record."""

    def __init__(self, cfg: CollectConfig) -> None:
        self.cfg = cfg
        self.root = check_collect_out(cfg)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CollectError(f"--out {self.root}: cannot write there ({e.strerror or e})"
                               ) from None
        self._lock = _lock(self.root)
        try:
            self._open(cfg)
        except BaseException:
            self._unlock()
            raise

    def _unlock(self) -> None:
        if self._lock is not None:
            self._lock.close()  # closing the file releases its flock
            self._lock = None

    def _open(self, cfg: CollectConfig) -> None:
        settings = cfg.sample_settings()
        self.writers: dict[SampleKind, ShardWriter] = {}
        for kind in cfg.kinds:
            d = self.root / cfg.dir_name(kind)
            meta = read_manifest(d).get("meta", {}) if (d / MANIFEST).is_file() else {}
            old = meta.get("collect", {}).get(cfg.scene)
            if old is not None and old != settings:
                diff = {k: (old.get(k), v) for k, v in settings.items() if old.get(k) != v}
                raise CollectError(
                    f"{d} holds {cfg.scene} piles collected with other settings "
                    f"(old, new: {diff}); resume with the same ones or use another --out")
            collect_meta = {**meta.get("collect", {}), cfg.scene: settings}
            extra = {}
            if kind is SampleKind.ADAPTATION:
                extra["place_source"] = (PlaceSource.PLACE_MODULE if cfg.pick_pass
                                         else PlaceSource.RANDOM).value
            self.writers[kind] = ShardWriter(
                d, kind, shard_size=_NO_AUTO_FLUSH, num_points=cfg.num_points,
                meta={"collector": "affordance.collect", "collect": collect_meta, **extra})
        self.skipped = self._read_skipped()

    def _read_skipped(self) -> list[dict[str, Any]]:
        path = self.root / SKIPPED
        self.failures: list[dict[str, Any]] = []
        if not path.is_file():
            return []
        try:
            d = json.loads(path.read_text())
            if d.get("format") != SKIPPED_FORMAT:
                raise ValueError("not a skipped-piles record")
            self.failures = list(d.get("failures", []))
            return [dict(scene=str(p["scene"]), pile_seed=int(p["pile_seed"]),
                         kind=str(p["kind"]), reason=str(p["reason"])) for p in d["piles"]]
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CollectError(f"{path}: unreadable ({e}); delete it to redo those piles"
                               ) from None

    def done(self, kind: SampleKind) -> set[tuple[str, int]]:
        return self.writers[kind].completed_piles() | {
            (p["scene"], p["pile_seed"]) for p in self.skipped
            if p["kind"] == self.cfg.dir_name(kind)}

    def write(self, res: PileResult) -> None:
        job = res.job
        wrote_skip = False
        for kind, samples, asked in ((SampleKind.RETRIEVAL, res.retrieval, job.retrievals),
                                     (SampleKind.ADAPTATION, res.adaptation,
                                      job.pick_places)):
            if not asked:
                continue  # this kind of the pile was on disk already
            if samples:
                # One shard per pile and kind: a pile is never split over shards, so
                # completed_piles() is exact and a pile is on disk whole or not at all.
                self.writers[kind].extend(samples)
                self.writers[kind].flush()
            else:
                why = res.skipped or ", ".join(f"{k} {v}" for k, v in res.dropped.items())
                self.skipped.append(dict(scene=job.scene, pile_seed=job.pile_seed,
                                         kind=self.cfg.dir_name(kind),
                                         reason=why or "no samples"))
                wrote_skip = True
        if wrote_skip:
            self._write_skipped()

    def record_failures(self, res: PileResult) -> None:
        """Exceptions of failed tries of a pile (kept with the skipped piles' record)."""
        if res.failures:
            self.failures.append(dict(scene=res.job.scene, pile_seed=res.job.pile_seed,
                                      failures=list(res.failures)))
            self._write_skipped()

    def _write_skipped(self) -> None:
        text = json.dumps({"format": SKIPPED_FORMAT, "piles": self.skipped,
                           "failures": self.failures}, indent=1)
        atomic_write_text(self.root / SKIPPED, text)

    def rejected(self) -> set[tuple[str, int]]:
        """Piles that gave no sample of any kind this run collects (replaced by later
        seeds of the stream)."""
        by_pile: dict[tuple[str, int], set[str]] = {}
        for p in self.skipped:
            by_pile.setdefault((p["scene"], p["pile_seed"]), set()).add(p["kind"])
        names = {self.cfg.dir_name(k) for k in self.cfg.kinds}
        return {pile for pile, kinds in by_pile.items() if names <= kinds}

    def close(self) -> None:
        try:
            for w in self.writers.values():
                w.close()
        finally:
            self._unlock()


def _lock(root: pathlib.Path):
    """An exclusive ``flock`` on ``root/collect.lock`` (released when the process ends, even
    killed); a second collection into the same folder fails with one line."""
    import fcntl

    f = open(root / LOCK, "a+")  # noqa: SIM115 - held for the sink's lifetime
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise CollectError(f"another collection is writing into {root} (it holds "
                           f"{root / LOCK}); wait for it to end or use another --out"
                           ) from None
    return f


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


def plan(cfg: CollectConfig, sink: _Sink | None = None) -> PilePlan:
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
            garments=cfg.garments, resolution=cfg.resolution, categories=cfg.categories,
            num_points=cfg.num_points, arch=cfg.arch, chain=cfg.chain,
            place_checkpoint=cfg.place_checkpoint))
    else:
        out.exhausted = out.already + len(out.jobs) < cfg.piles
    return out


def _results(cfg: CollectConfig, jobs: list[PileJob]) -> Iterator[PileResult]:
    cores = os.cpu_count() or 1
    if cfg.backend is Backend.RAY:
        workers = cfg.workers or _ray_cpus(cfg.address)
        threads = cfg.threads_per_worker or 1  # a Ray task holds one CPU
    else:
        workers = cfg.workers or cores
        threads = cfg.threads_per_worker or max(1, cores // workers)
    jobs = [dataclasses.replace(j, threads=threads) for j in jobs]
    if cfg.backend is Backend.RAY:
        return _run_ray(jobs, workers, cfg.address)
    if workers == 1:
        return _run_in_process(jobs)  # no process to spawn for one worker
    return _run_pool(jobs, workers)


def collect(cfg: CollectConfig, on_pile: Callable[[PileResult], None] | None = None
            ) -> CollectStats:
    """Run (or resume) a collection until ``cfg.piles`` piles are accepted (a rejected pile
    is replaced by the next seed of the stream, in rounds); returns its
    :class:`CollectStats`. ``on_pile`` is called after each pile is on disk. A second run
    into the same folder fails (:class:`CollectError`) while this one holds its lock."""
    from tqdm import tqdm

    start = time.perf_counter()
    sink = _Sink(cfg)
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
            results = _results(cfg, jobs)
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
        resolution=a.resolution,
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
    # Run the imported module's main, not this __main__ copy: workers unpickle jobs and
    # functions by their module name, which must be affordance.collect in every process.
    from affordance.collect import main as _main

    raise SystemExit(_main())
