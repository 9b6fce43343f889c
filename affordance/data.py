"""On-disk dataset of executed retrievals and adaptations: samples, format, writer, reader.

Layout: a directory (one per writer; a root whose subdirectories are such directories is
read as their union, which is how parallel collectors share a dataset)::

    DIR/manifest.json
    DIR/shard-00000.npz
    DIR/shard-00001.npz ...

``manifest.json`` is the source of truth: a shard file not listed there (left by a crash
between writing the shard and the manifest) is ignored and later overwritten::

    {"format": "taichi-garment-affordance-data", "version": 2,
     "sample_kind": "retrieval" | "adaptation", "num_points": N, "num_samples": int,
     "shards": [{"file": "shard-00000.npz", "num_samples": int,
                 "scenes": {scene: count}, "labels": {"0": n, "1": n, "255": n},
                 "piles": [[scene, pile_seed], ...]}, ...],
     "meta": {free-form collector info}, "updated": ISO-8601 UTC}

Each shard is an uncompressed ``.npz`` (``np.load(allow_pickle=False)`` reads it) of ``M``
samples stacked on the first axis, all with the same point count ``N`` (4096 in the paper).
Version 2 stores each distinct observed cloud once: ``clouds`` f4 (C, N, 3) and
``cloud_index`` i4 (M,), the cloud of each sample (the samples of one pile share it);
``points`` below is ``clouds[cloud_index]``. Version 1 shards (``points`` per sample) are
still read, also mixed with version 2 ones in one directory:

============== ============ ==================================================================
key            dtype, shape meaning
============== ============ ==================================================================
points         f4 (M, N, 3) observed cloud, world frame, metres (fixture points removed)
garment_ids    i2 (M, N)    garment of each point (index into ``categories``; -1 unknown)
categories     U  (M, G)    category name of garment g; "" past the pile's last garment
label          u1 (M,)      1 success, 0 failure; 255 = not labelled yet (adaptation only)
scene          U  (M,)      scene name ("washer", "sofa", "basket", ...)
pile_seed      i8 (M,)      seed of the pile; (scene, pile_seed) identifies a pile
reason         U  (M,)      why it failed ("floor", "dragged", ...); "" on success
============== ============ ==================================================================

Retrieval samples (``sample_kind == "retrieval"``) add ``action_point`` f4 (M, 3), the grasp
point, and ``action_index`` i4 (M,), the index of the cloud point nearest to it.

Adaptation samples (pick-and-place, ``"adaptation"``; the data of both the pick and the place
module) add ``pick_point``/``place_point`` f4 (M, 3), ``pick_index``/``place_index`` i4 (M,)
(nearest cloud points) and ``points_after`` f4 (M, N, 3), the cloud after the action. Their
label is the margin rule on the retrieval affordance before/after, which needs a trained
retrieval model, so a collector usually writes ``label = 255`` and ``p_high_before`` /
``p_high_after`` f4 (M,) as NaN; the trainer labels them with a retrieval checkpoint.

Where an adaptation sample's place came from is the manifest's ``meta["place_source"]``
(:class:`PlaceSource`): ``"random"`` (the random strategy's first pass; the default of a
manifest without it) or ``"place_module"`` (the second pass, the place module's best place
for a random pick: the data of the paper's pick label). A failed pick-and-place keeps its
judge's reason (``"adaptation_out_of_pile"``, ...), which makes its label 0.

Writers: :class:`ShardWriter` (atomic shards and manifest, resumable). Readers:
:func:`read_shard`, :func:`load_dirs` (every shard checked by :func:`check_samples`); the
torch Dataset over them is :class:`~affordance.dataset.ShardDataset` (split by pile, so the
same pile never lands in train and val), and ``python -m affordance.dataset stats DIR`` its
CLI.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import enum
import json
import os
import pathlib
import re
import zipfile
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

import numpy as np

from taichi_garment.atomic import atomic_write

from .modules import ModuleKind

__all__ = [
    "DATA_FORMAT",
    "UNLABELLED",
    "DataError",
    "SampleKind",
    "RetrievalSample",
    "AdaptationSample",
    "ShardWriter",
    "FIELDS",
    "read_manifest",
    "read_shard",
    "dataset_dirs",
    "load_dirs",
    "check_samples",
    "LABEL_VALUES",
    "PlaceSource",
    "place_sources",
]

DATA_FORMAT = "taichi-garment-affordance-data"
DATA_VERSION = 2
READABLE_VERSIONS = (1, 2)  # 1: one cloud per sample; 2: one cloud per distinct cloud
MANIFEST = "manifest.json"
UNLABELLED = 255
_SHARD_RE = re.compile(r"^shard-(\d{5,})\.npz$")


class DataError(ValueError):
    """Unusable dataset input (missing directory, bad manifest or shard, wrong kind)."""


class SampleKind(enum.Enum):
    RETRIEVAL = "retrieval"
    ADAPTATION = "adaptation"

    @classmethod
    def for_module(cls, kind: ModuleKind) -> SampleKind:
        # The pick and the place module learn from the same pick-and-place outcomes.
        return cls.RETRIEVAL if kind is ModuleKind.RETRIEVAL else cls.ADAPTATION


class PlaceSource(enum.Enum):
    """Where the place points of an adaptation dataset came from."""

    RANDOM = "random"  # the random strategy (first pass)
    PLACE_MODULE = "place_module"  # the place module's argmax for the pick (second pass)


# The fields of a shard of each sample kind (the table above).
_COMMON = ("points", "garment_ids", "categories", "label", "scene", "pile_seed", "reason")
FIELDS = {
    SampleKind.RETRIEVAL: _COMMON + ("action_point", "action_index"),
    SampleKind.ADAPTATION: _COMMON
    + (
        "pick_point",
        "pick_index",
        "place_point",
        "place_index",
        "points_after",
        "p_high_before",
        "p_high_after",
    ),
}


# --------------------------------------------------------------------------- samples


def nearest_index(points: np.ndarray, p: np.ndarray) -> int:
    return int(np.argmin(np.square(points - p[None, :]).sum(1)))


def _cloud(name: str, a: Any) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=np.float32)
    if a.ndim != 2 or a.shape[1] != 3 or a.shape[0] == 0:
        raise ValueError(f"{name} must be (N, 3), got {a.shape}")
    if not np.isfinite(a).all():
        raise ValueError(f"{name} has non-finite values")
    return a


def _point(name: str, a: Any) -> np.ndarray:
    a = np.asarray(a, dtype=np.float32).reshape(-1)
    if a.shape != (3,) or not np.isfinite(a).all():
        raise ValueError(f"{name} must be 3 finite numbers, got {a}")
    return a


def _index(name: str, i: int | None, points: np.ndarray, p: np.ndarray) -> int:
    if i is None:
        return nearest_index(points, p)
    i = int(i)
    if not 0 <= i < len(points):
        raise ValueError(f"{name} {i} out of range [0, {len(points)})")
    return i


def _common(s: Any) -> None:
    pts = _cloud("points", s.points)
    object.__setattr__(s, "points", pts)
    gid = np.asarray(s.garment_ids)
    if gid.shape != (len(pts),):
        raise ValueError(f"garment_ids must be ({len(pts)},), got {gid.shape}")
    object.__setattr__(s, "garment_ids", gid.astype(np.int16))
    cats = tuple(
        str(c) for c in ([s.categories] if isinstance(s.categories, str) else s.categories)
    )
    if len(gid) and gid.max() >= len(cats):
        raise ValueError(f"garment id {int(gid.max())} has no entry in categories {cats}")
    object.__setattr__(s, "categories", cats)
    object.__setattr__(s, "scene", str(s.scene))
    object.__setattr__(s, "pile_seed", int(s.pile_seed))
    object.__setattr__(s, "reason", str(s.reason))
    if not s.scene:
        raise ValueError("scene must be a non-empty name")


@dataclasses.dataclass(frozen=True)
class RetrievalSample:
    """One executed retrieval: grasp at ``action_point`` of the cloud ``points``."""

    points: np.ndarray
    garment_ids: np.ndarray
    categories: Sequence[str]
    action_point: np.ndarray
    label: int
    scene: str
    pile_seed: int
    reason: str = ""
    action_index: int | None = None  # None: the cloud point nearest to action_point

    kind = SampleKind.RETRIEVAL

    def __post_init__(self) -> None:
        _common(self)
        object.__setattr__(self, "action_point", _point("action_point", self.action_point))
        object.__setattr__(
            self,
            "action_index",
            _index("action_index", self.action_index, self.points, self.action_point),
        )
        if int(self.label) not in (0, 1):
            raise ValueError(f"retrieval label must be 0 or 1, got {self.label}")
        object.__setattr__(self, "label", int(self.label))


@dataclasses.dataclass(frozen=True)
class AdaptationSample:
    """One executed pick-and-place: ``points`` before, ``points_after`` after."""

    points: np.ndarray
    garment_ids: np.ndarray
    categories: Sequence[str]
    pick_point: np.ndarray
    place_point: np.ndarray
    points_after: np.ndarray
    scene: str
    pile_seed: int
    reason: str = ""
    label: int = UNLABELLED
    p_high_before: float = float("nan")
    p_high_after: float = float("nan")
    pick_index: int | None = None
    place_index: int | None = None

    kind = SampleKind.ADAPTATION

    def __post_init__(self) -> None:
        _common(self)
        after = _cloud("points_after", self.points_after)
        if after.shape != self.points.shape:
            raise ValueError(f"points_after {after.shape} must match points {self.points.shape}")
        object.__setattr__(self, "points_after", after)
        for name in ("pick", "place"):
            p = _point(f"{name}_point", getattr(self, f"{name}_point"))
            object.__setattr__(self, f"{name}_point", p)
            object.__setattr__(
                self,
                f"{name}_index",
                _index(f"{name}_index", getattr(self, f"{name}_index"), self.points, p),
            )
        if int(self.label) not in (0, 1, UNLABELLED):
            raise ValueError(f"adaptation label must be 0, 1 or {UNLABELLED}, got {self.label}")
        object.__setattr__(self, "label", int(self.label))


Sample = RetrievalSample | AdaptationSample


# --------------------------------------------------------------------------- files


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def read_manifest(root: os.PathLike | str) -> dict:
    """The manifest of one dataset directory, validated; :class:`DataError` otherwise."""
    root = pathlib.Path(root)
    _require_dataset_dir(root)
    path = root / MANIFEST
    if not path.is_file():
        raise DataError(f"{root}: no {MANIFEST} (not a dataset directory)")
    try:
        m = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise DataError(f"{path}: unreadable manifest ({e})") from None
    if not isinstance(m, dict) or m.get("format") != DATA_FORMAT:
        raise DataError(f"{path}: not a {DATA_FORMAT} manifest")
    if m.get("version") not in READABLE_VERSIONS:
        raise DataError(
            f"{path}: format version {m.get('version')}, this code reads "
            f"{', '.join(str(v) for v in READABLE_VERSIONS)}"
        )
    try:
        SampleKind(m["sample_kind"])
        int(m["num_points"])
        shards = m["shards"]
        total = sum(int(s["num_samples"]) for s in shards)
        [str(s["file"]) for s in shards]
    except (KeyError, TypeError, ValueError) as e:
        raise DataError(f"{path}: malformed manifest ({type(e).__name__}: {e})") from None
    if total != m.get("num_samples"):
        raise DataError(f"{path}: num_samples {m.get('num_samples')} != sum over shards {total}")
    return m


def _require_dataset_dir(root: pathlib.Path) -> None:
    """DataError unless ``root`` is a folder (a file and a missing path are told apart)."""
    if root.is_file():
        raise DataError(f"{root} is a file, not a dataset directory (give the folder that "
                        f"holds {MANIFEST})")
    if not root.is_dir():
        raise DataError(f"{root}: no such dataset directory")


def dataset_dirs(root: pathlib.Path) -> list[pathlib.Path]:
    """The dataset directories of ``root``: itself when it holds a manifest, otherwise its
    subdirectories that do (parallel collectors' outputs); :class:`DataError` if none."""
    _require_dataset_dir(root)
    if (root / MANIFEST).is_file():
        return [root]
    subs = sorted(p for p in root.iterdir() if (p / MANIFEST).is_file())
    if not subs:
        raise DataError(f"{root}: no {MANIFEST} here or in its subdirectories")
    return subs


class ShardWriter:
    """Append samples to a dataset directory, ``shard_size`` per shard.

    Crash-safe and resumable: a shard is written to a temp file and renamed, then the manifest
    is rewritten the same way, so the manifest only ever lists complete shards. Reopening a
    directory continues after its last listed shard; :meth:`completed_piles` tells a collector
    which piles it need not redo. Samples still buffered at a crash are lost (at most
    ``shard_size - 1``): collect them again. One writer per directory (parallel collectors:
    one subdirectory each; :class:`~affordance.dataset.ShardDataset` reads a root of those).
    """

    def __init__(
        self,
        root: os.PathLike | str,
        sample_kind: SampleKind | str,
        *,
        shard_size: int = 256,
        num_points: int | None = None,
        meta: Mapping[str, Any] | None = None,
    ) -> None:
        if shard_size <= 0:
            raise ValueError(f"shard_size must be > 0, got {shard_size}")
        self.root = pathlib.Path(root)
        self.sample_kind = SampleKind(sample_kind)
        self.shard_size = shard_size
        self._buffer: list[Sample] = []
        if (self.root / MANIFEST).is_file():
            m = read_manifest(self.root)
            if m["sample_kind"] != self.sample_kind.value:
                raise DataError(
                    f"{self.root}: holds {m['sample_kind']} samples, not {self.sample_kind.value}"
                )
            if num_points is not None and int(m["num_points"]) not in (0, num_points):
                raise DataError(
                    f"{self.root}: clouds of {m['num_points']} points, not {num_points}"
                )
            if num_points is not None:
                m["num_points"] = int(num_points)
            if meta:
                m["meta"] = {**m.get("meta", {}), **dict(meta)}
            # New shards are written in the current format; this code reads both.
            m["version"] = DATA_VERSION
            self._manifest = m
        else:
            self.root.mkdir(parents=True, exist_ok=True)
            self._manifest = {
                "format": DATA_FORMAT,
                "version": DATA_VERSION,
                "sample_kind": self.sample_kind.value,
                "num_points": int(num_points or 0),
                "num_samples": 0,
                "shards": [],
                "meta": dict(meta or {}),
                "updated": _now(),
            }
            self._write_manifest()
        for stale in self.root.glob(".*.tmp"):  # a crash mid-write leaves these
            stale.unlink(missing_ok=True)
        used = [
            int(_SHARD_RE.match(s["file"]).group(1))
            for s in self._manifest["shards"]
            if _SHARD_RE.match(s["file"])
        ]
        self._next = max(used, default=-1) + 1

    @property
    def num_samples(self) -> int:
        """Samples safely on disk (listed in the manifest)."""
        return int(self._manifest["num_samples"])

    @property
    def num_buffered(self) -> int:
        return len(self._buffer)

    @property
    def num_points(self) -> int:
        return int(self._manifest["num_points"])

    def completed_piles(self) -> set[tuple[str, int]]:
        """``(scene, pile_seed)`` of every pile with at least one sample on disk."""
        return {(str(s), int(p)) for sh in self._manifest["shards"] for s, p in sh["piles"]}

    def add(self, sample: Sample) -> None:
        if sample.kind is not self.sample_kind:
            raise ValueError(f"a {sample.kind.value} sample in a {self.sample_kind.value} dataset")
        n = len(sample.points)
        if self.num_points == 0:
            self._manifest["num_points"] = n
        elif n != self.num_points:
            raise ValueError(f"cloud of {n} points in a dataset of {self.num_points}-point clouds")
        self._buffer.append(sample)
        if len(self._buffer) >= self.shard_size:
            self.flush()

    def extend(self, samples: Iterable[Sample]) -> None:
        for s in samples:
            self.add(s)

    def flush(self) -> pathlib.Path | None:
        """Write the buffered samples as one shard (none buffered: no-op)."""
        if not self._buffer:
            return None
        arrays = _stack(self._buffer, self.sample_kind)
        name = f"shard-{self._next:05d}.npz"
        stored = _share_clouds(arrays)
        atomic_write(self.root / name, lambda f: np.savez(f, **stored))
        labels = collections.Counter(int(v) for v in arrays["label"])
        scenes = collections.Counter(str(v) for v in arrays["scene"])
        piles = sorted({(str(s), int(p)) for s, p in zip(arrays["scene"], arrays["pile_seed"])})
        self._manifest["shards"].append(
            {
                "file": name,
                "num_samples": len(self._buffer),
                "scenes": dict(sorted(scenes.items())),
                "labels": {str(k): v for k, v in sorted(labels.items())},
                "piles": [list(p) for p in piles],
            }
        )
        self._manifest["num_samples"] += len(self._buffer)
        self._write_manifest()
        self._buffer.clear()
        self._next += 1
        return self.root / name

    def close(self) -> None:
        self.flush()

    def __enter__(self) -> ShardWriter:
        return self

    def __exit__(self, *exc) -> None:
        # Flushing on an exception too: the buffered samples are complete and valid.
        self.close()

    def _write_manifest(self) -> None:
        self._manifest["updated"] = _now()
        text = json.dumps(self._manifest, indent=1).encode()
        atomic_write(self.root / MANIFEST, lambda f: f.write(text))


def _stack(samples: Sequence[Sample], kind: SampleKind) -> dict[str, np.ndarray]:
    g = max(1, max(len(s.categories) for s in samples))
    out: dict[str, np.ndarray] = {
        "points": np.stack([s.points for s in samples]).astype(np.float32),
        "garment_ids": np.stack([s.garment_ids for s in samples]).astype(np.int16),
        "categories": np.array(
            [list(s.categories) + [""] * (g - len(s.categories)) for s in samples], dtype=str
        ),
        "label": np.array([s.label for s in samples], dtype=np.uint8),
        "scene": np.array([s.scene for s in samples], dtype=str),
        "pile_seed": np.array([s.pile_seed for s in samples], dtype=np.int64),
        "reason": np.array([s.reason for s in samples], dtype=str),
    }
    if kind is SampleKind.RETRIEVAL:
        out["action_point"] = np.stack([s.action_point for s in samples]).astype(np.float32)
        out["action_index"] = np.array([s.action_index for s in samples], dtype=np.int32)
    else:
        for name in ("pick", "place"):
            out[f"{name}_point"] = np.stack([getattr(s, f"{name}_point") for s in samples])
            out[f"{name}_index"] = np.array(
                [getattr(s, f"{name}_index") for s in samples], dtype=np.int32
            )
        out["points_after"] = np.stack([s.points_after for s in samples]).astype(np.float32)
        for name in ("p_high_before", "p_high_after"):
            out[name] = np.array([getattr(s, name) for s in samples], dtype=np.float32)
    return out


def _share_clouds(arrays: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The stored form of a shard: ``points`` (M, N, 3) as its distinct ``clouds`` and each
    sample's ``cloud_index`` (the samples of one pile share one observation)."""
    out = {k: v for k, v in arrays.items() if k != "points"}
    points = arrays["points"]
    seen: dict[bytes, int] = {}  # exact bytes: only bit-identical clouds are shared
    index = np.array([seen.setdefault(np.ascontiguousarray(c).tobytes(), len(seen))
                      for c in points], dtype=np.int32)
    first = np.unique(index, return_index=True)[1]  # in order of first occurrence
    out["clouds"] = points[first]
    out["cloud_index"] = index
    return out


def read_shard(path: os.PathLike | str, sample_kind: SampleKind | str) -> dict[str, np.ndarray]:
    """Every field of one shard (either format version) with ``points`` per sample."""
    path = pathlib.Path(path)
    keys = FIELDS[SampleKind(sample_kind)]
    with np.load(path, allow_pickle=False) as z:
        expect = len(z["label"])
    return _load_shard(path, keys, expect)


def _load_shard(path: pathlib.Path, keys: Sequence[str], expect: int) -> dict[str, np.ndarray]:
    if not path.is_file():
        raise DataError(f"{path}: shard listed in the manifest is missing")
    if not zipfile.is_zipfile(path):
        # np.load would try it as a pickle and advise allow_pickle=True: never do that.
        raise DataError(f"{path}: not an npz shard (damaged or not written by this code); "
                        "delete it and its manifest entry, or collect that pile again")
    try:
        with np.load(path, allow_pickle=False) as z:
            files = set(z.files)
            shared = "points" not in files and {"clouds", "cloud_index"} <= files
            stored = [k for k in keys if not (shared and k == "points")]
            missing = [k for k in stored if k not in files]
            if missing:
                raise DataError(f"{path}: shard lacks {missing}")
            out = {k: z[k] for k in stored}
            if shared and "points" in keys:
                clouds, index = z["clouds"], z["cloud_index"]
                if index.ndim != 1 or len(index) and not (
                        0 <= index.min() and index.max() < len(clouds)):
                    raise DataError(f"{path}: cloud_index outside its {len(clouds)} clouds")
                out["points"] = clouds[index]
    except DataError:
        raise
    except Exception as e:  # zipfile / numpy raise many types for a damaged file
        if "pickle" in str(e):  # numpy's text advises allow_pickle=True: unsafe, not ours
            raise DataError(f"{path}: holds pickled objects, not a shard of this format"
                            ) from None
        raise DataError(f"{path}: unreadable shard ({type(e).__name__}: {e})") from None
    bad = [k for k, v in out.items() if len(v) != expect]
    if bad:
        raise DataError(f"{path}: {bad} hold a different sample count than the manifest's {expect}")
    return out


def _pad_cols(arrays: list[np.ndarray]) -> np.ndarray:
    g = max(a.shape[1] for a in arrays)
    return np.concatenate(
        [np.pad(a, ((0, 0), (0, g - a.shape[1])), constant_values="") for a in arrays]
    )


LABEL_VALUES = (0, 1, UNLABELLED)
"""The labels the format allows: failure, success, not labelled yet."""
_INDEX_KEYS = ("action_index", "pick_index", "place_index")


def check_samples(arrays: Mapping[str, np.ndarray], where: str, *,
                  labels: Sequence[int] = LABEL_VALUES) -> None:
    """Refuse, with one :class:`DataError` line naming ``where``, samples that no module
    may learn from: non-finite ``points`` / ``points_after``, a label outside ``labels``
    (the format's 0, 1 and 255), or a supervised index outside the cloud. The one check of
    ``train`` (every shard it loads, and in-memory :class:`~affordance.train.ArrayData`)
    and ``dataset stats``, so both accept and refuse the same data."""
    n_points = None
    for key in ("points", "points_after"):
        if key not in arrays:
            continue
        a = np.asarray(arrays[key])
        n_points = a.shape[1] if a.ndim == 3 else n_points
        bad = ~np.isfinite(a.reshape(len(a), -1)).all(axis=1)
        if bad.any():
            raise DataError(f"{where}: {int(bad.sum())} sample(s) with non-finite {key} "
                            f"(first: sample {int(np.flatnonzero(bad)[0])})")
    if "label" in arrays:
        lab = np.asarray(arrays["label"])
        bad = ~np.isin(lab, labels)
        if bad.any():
            allowed = ", ".join(str(v) for v in labels[:-1]) + f" or {labels[-1]}"
            found = sorted({float(v) if lab.dtype.kind == "f" else int(v) for v in lab[bad]})
            raise DataError(f"{where}: labels must be {allowed}; found {found[:5]} in "
                            f"{int(bad.sum())} sample(s)")
    if n_points is not None:
        for key in _INDEX_KEYS:
            if key in arrays:
                idx = np.asarray(arrays[key])
                bad = (idx < 0) | (idx >= n_points)
                if bad.any():
                    raise DataError(f"{where}: {key} out of range [0, {n_points}) in "
                                    f"{int(bad.sum())} sample(s)")


def load_dirs(
    dirs: Sequence[pathlib.Path], keys: Sequence[str], kind: SampleKind | None
) -> tuple[dict[str, np.ndarray], SampleKind, int]:
    """The ``keys`` of every shard of ``dirs``; every shard is read whole and checked
    (:func:`check_samples`), whatever ``keys`` asks for."""
    parts: dict[str, list[np.ndarray]] = {k: [] for k in keys}
    kinds, npts = set(), set()
    for d in dirs:
        m = read_manifest(d)
        k = SampleKind(m["sample_kind"])
        if kind is not None and k is not kind:
            raise DataError(f"{d}: holds {k.value} samples, {kind.value} samples needed")
        kinds.add(k)
        npts.add(int(m["num_points"]))
        for sh in m["shards"]:
            arr = _load_shard(d / sh["file"], FIELDS[k], int(sh["num_samples"]))
            check_samples(arr, str(d / sh["file"]))
            for key in keys:
                parts[key].append(arr[key])
    if len(kinds) > 1 or len(npts - {0}) > 1:
        raise DataError(f"{dirs[0].parent}: subdatasets mix sample kinds or cloud sizes")
    out = {}
    for key, arrs in parts.items():
        if not arrs:
            out[key] = np.zeros((0,), dtype=np.float32)
        elif key == "categories":
            out[key] = _pad_cols(arrs)
        else:
            out[key] = np.concatenate(arrs)
    return out, kinds.pop(), max(npts)


def place_sources(root: os.PathLike | str) -> set[PlaceSource]:
    """The place sources of the adaptation datasets under ``root`` (a manifest without
    ``meta["place_source"]`` is random-strategy data)."""
    out = set()
    for d in dataset_dirs(pathlib.Path(root)):
        source = read_manifest(d).get("meta", {}).get("place_source", PlaceSource.RANDOM.value)
        try:
            out.add(PlaceSource(source))
        except ValueError:
            raise DataError(f"{d}: unknown place_source {source!r}") from None
    return out
