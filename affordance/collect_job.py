"""One pile of a collection, as a worker runs it: build the pile, observe and snapshot it,
and try its random actions from that snapshot (see :mod:`affordance.collect` for the
strategy).

A :class:`PileJob` is plain data (it crosses process bounds) and :func:`collect_pile_retried`
returns a :class:`PileResult` holding the samples; a worker writes nothing. Every random
draw is seeded by the pile (:func:`pile_seed`, :func:`action_rng`), so the samples do not
depend on which worker runs the job. A worker process keeps one Taichi runtime, one env per
settings and one place module per checkpoint across its jobs.
"""

from __future__ import annotations

import collections
import dataclasses
import time
from typing import Any

import numpy as np

from scenes.config import DEFAULT_ARCH

from .data import AdaptationSample, RetrievalSample, SampleKind

__all__ = [
    "PILE_TRIES",
    "PileJob",
    "PileResult",
    "pile_seed",
    "action_rng",
    "sample_retrieval_indices",
    "sample_pick_place_indices",
    "init_runtime",
    "init_pool_worker",
    "collect_pile",
    "collect_pile_retried",
]

PILE_TRIES = 3  # tries of a pile whose task raises, before it is given up (and replaced)
# Separate random streams per action kind: redoing only the pick-and-place samples of a
# pile (its retrieval shard made it to disk, its adaptation shard did not) draws the same
# pairs as a run that did both.
_STREAM = {SampleKind.RETRIEVAL: 1, SampleKind.ADAPTATION: 2}
_PICK_PASS_STREAM = 3  # the pick pass's random picks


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
    resolution_scale: float | None = None

    def env_key(self) -> tuple:
        """The settings of the env a worker keeps for this job."""
        return (self.scene, self.garments, self.resolution, self.resolution_scale,
                self.categories, self.num_points)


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


def init_runtime(arch: str, threads: int | None, *, compile_note: bool = True) -> None:
    """Start this process's Taichi runtime (once; a pool worker starts it up front), saying
    so when it finds no compiled kernel (``compile_note``)."""
    import taichi_garment as tg
    from taichi_garment.progress import note_first_compile

    tg.ensure_init(arch, num_threads=threads)
    if compile_note:
        note_first_compile()  # each worker that finds no compiled kernel says so


def init_pool_worker(arch: str, threads: int | None, torch_threads: bool = False,
                     compile_note: bool = True) -> None:
    """Initialiser of a spawned pool worker (collection and evaluation): Ctrl-C reaches the
    whole process group, so the worker ignores it and the parent alone stops the pool
    (instead of every worker dying with its own traceback); then the Taichi runtime on
    ``threads`` threads, saying so when it finds no compiled kernel (``compile_note``: an
    evaluation's parent says it once instead), and with ``torch_threads`` (workers that
    run the networks) torch on as many: both runtimes share the worker's part of the
    cores."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if torch_threads and threads:
        import torch

        torch.set_num_threads(threads)
    init_runtime(arch, threads, compile_note=compile_note)


def _env_for(job: PileJob):
    from scenes.env import GarmentPileEnv

    key = job.env_key()
    if key not in _ENVS:
        init_runtime(job.arch, job.threads)
        _ENVS[key] = GarmentPileEnv(job.scene, garments=job.garments,
                                    resolution=job.resolution,
                                    resolution_scale=job.resolution_scale,
                                    categories=job.categories, arch=job.arch,
                                    num_points=job.num_points)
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
    _ENVS.pop(job.env_key(), None)
