"""Where the piles of a collection run: this process, a pool of spawn-context processes, or
Ray tasks (:class:`~affordance.collect_config.Backend`). :func:`run_piles` picks the backend
and the threads per worker of a run and yields each pile's
:class:`~affordance.collect_job.PileResult` as it finishes (in any order); the caller writes
them.
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import os
from collections.abc import Iterator, Sequence

from .collect_config import Backend, CollectConfig, CollectError
from .collect_job import PILE_TRIES, PileJob, PileResult, collect_pile_retried, init_pool_worker

__all__ = ["RAY_HINT", "as_finished", "ray_init", "run_piles"]

RAY_HINT = 'the ray backend needs Ray: pip install "taichi-garment[ray]"'


def run_piles(cfg: CollectConfig, jobs: list[PileJob]) -> Iterator[PileResult]:
    """The results of ``jobs`` on ``cfg``'s backend, as they finish. ``cfg.workers`` None:
    every core (local) or every Ray CPU (ray); threads per worker: ``cfg.threads_per_worker``
    or cores / workers (1 on Ray). The iterator's ``close()``, where it has one, stops the
    pool or cancels the Ray tasks still running."""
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


def _run_in_process(jobs: Sequence[PileJob]) -> Iterator[PileResult]:
    for job in jobs:
        yield collect_pile_retried(job)


def _run_pool(jobs: Sequence[PileJob], workers: int) -> Iterator[PileResult]:
    ctx = multiprocessing.get_context("spawn")  # fork would copy a live Taichi runtime
    pool = ctx.Pool(min(workers, len(jobs)), initializer=init_pool_worker,
                    initargs=(jobs[0].arch, jobs[0].threads))
    try:
        yield from as_finished(pool, collect_pile_retried, jobs)
        pool.close()
    finally:
        pool.terminate()
        pool.join()


#: s, the longest the parent waits for a pile's result without looking at its signals.
POLL_S = 0.5


def as_finished(pool, fn, items, poll: float = POLL_S) -> Iterator:
    """``fn`` of each of ``items`` in ``pool``, yielded as they finish, one at a time per
    worker (an interruption loses at most one pile per worker).

    The wait is cut into slices of ``poll`` s. A wait with no timeout never returned for a
    Ctrl-C: the kernel may hand a process's SIGINT to any of its threads, often one of the
    pool's own, and the main thread only runs Python's handler once its lock wait returns
    (a 2-worker collection went on for minutes after Ctrl-C)."""
    results = pool.imap_unordered(fn, items, chunksize=1)
    while True:
        try:
            yield results.next(timeout=poll)
        except multiprocessing.TimeoutError:
            continue
        except StopIteration:
            return


def ray_init(address: str | None):
    """The ``ray`` module, started (or joined at ``address``) once; :class:`CollectError`
    with :data:`RAY_HINT` when Ray is not installed."""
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
    ray = ray_init(address)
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
    ray = ray_init(address)
    return max(1, int(ray.cluster_resources().get("CPU", 1)))
