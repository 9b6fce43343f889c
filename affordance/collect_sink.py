"""The writer side of a collection: :class:`Sink`, the one writer (a
:class:`~affordance.data.ShardWriter` per sample kind, one shard per pile, plus the
skipped-piles record ``skipped.json``), the output folder's check and its ``collect.lock``.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

from taichi_garment.atomic import atomic_write_text

from .collect_config import CollectConfig, CollectError
from .collect_job import PileResult
from .data import MANIFEST, PlaceSource, SampleKind, ShardWriter, read_manifest

__all__ = ["SKIPPED", "LOCK", "SKIPPED_FORMAT", "Sink", "check_collect_out", "lock"]

SKIPPED = "skipped.json"
LOCK = "collect.lock"
SKIPPED_FORMAT = "taichi-garment-collect-skipped"
# ShardWriter's own size trigger is disabled (shards are cut per pile, see Sink.write).
_NO_AUTO_FLUSH = 1 << 40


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


class Sink:
    """The only writer: one ShardWriter per sample kind plus the skipped-piles record."""

    def __init__(self, cfg: CollectConfig) -> None:
        self.cfg = cfg
        self.root = check_collect_out(cfg)
        try:
            self.root.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise CollectError(f"--out {self.root}: cannot write there ({e.strerror or e})"
                               ) from None
        self._lock = lock(self.root)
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


def lock(root: pathlib.Path):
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
