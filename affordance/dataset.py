"""The dataset as training and inspection read it: :class:`ShardDataset` (the torch Dataset
of one module's samples), the train/val split by pile (:func:`pile_in_val`), batches that
keep a cloud's samples together (:func:`cloud_batches`) and the stats CLI::

    python -m affordance.dataset stats DIR [--json]

The on-disk format, its writer and its readers live in :mod:`affordance.data`.
"""

from __future__ import annotations

import collections
import enum
import json
import os
import pathlib
import sys
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import Dataset

from .data import (
    FIELDS,
    UNLABELLED,
    DataError,
    SampleKind,
    dataset_dirs,
    load_dirs,
    read_manifest,
)
from .modules import ModuleKind

__all__ = [
    "DataSplit",
    "ShardDataset",
    "cloud_batches",
    "pile_in_val",
    "spread_points",
    "SPREAD_POINTS",
    "choice_headroom",
    "dataset_stats",
    "main",
]


# --------------------------------------------------------------------------- split


class DataSplit(enum.Enum):
    TRAIN = "train"
    VAL = "val"
    ALL = "all"


def _pile_u(scene: str, pile_seed: int, seed: int) -> float:
    s = int(pile_seed) % (1 << 64)
    words = [int(seed) % (1 << 32), zlib.crc32(scene.encode()), s & 0xFFFFFFFF, s >> 32]
    return float(np.random.default_rng(words).random())


def pile_in_val(scene: str, pile_seed: int, val_fraction: float, seed: int = 0) -> bool:
    """Whether pile ``(scene, pile_seed)`` is held out: a draw seeded by the pile itself, so
    a pile's split never changes when the dataset grows."""
    return _pile_u(scene, pile_seed, seed) < val_fraction


def _val_mask(
    scene: np.ndarray, pile_seed: np.ndarray, val_fraction: float, seed: int
) -> np.ndarray:
    piles = sorted({(str(s), int(p)) for s, p in zip(scene, pile_seed)})
    u = {p: _pile_u(*p, seed) for p in piles}
    val = {p for p in piles if u[p] < val_fraction}
    # Small datasets can draw no held-out pile at all (or only held-out ones); force one
    # each way so that there is something to validate and to train on.
    if val_fraction > 0 and len(piles) >= 2:
        if not val:
            val = {min(piles, key=u.get)}
        if len(val) == len(piles):
            val.discard(max(piles, key=u.get))
    return np.array([(str(s), int(p)) in val for s, p in zip(scene, pile_seed)], dtype=bool)


# --------------------------------------------------------------------------- dataset


SPREAD_POINTS = 16  # most points a label spreads to (the supervised one included)


def spread_points(points: np.ndarray, garment_ids: np.ndarray, index: np.ndarray,
                  radius: float) -> tuple[np.ndarray, np.ndarray]:
    """For each sample, the supervised point ``index`` and the nearest points of its cloud
    (``points`` (M, N, 3) m, ``garment_ids`` (M, N)) on the same garment within ``radius``
    m of it (none when its garment is unknown), at most :data:`SPREAD_POINTS` in all:
    indices (M, K) int64 (the supervised point first; padding repeats it) and weights
    (M, K) float32 (1, padding 0)."""
    m = len(index)
    idx = np.repeat(np.asarray(index, dtype=np.int64)[:, None], SPREAD_POINTS, axis=1)
    weight = np.zeros((m, SPREAD_POINTS), dtype=np.float32)
    for i in range(m):
        a = int(index[i])
        if garment_ids[i, a] < 0:  # a point of no known garment spreads to nothing
            weight[i, 0] = 1.0
            continue
        d = np.linalg.norm(points[i] - points[i, a], axis=1)
        near = np.flatnonzero((d <= radius) & (garment_ids[i] == garment_ids[i, a]))
        near = near[near != a]
        near = near[np.argsort(d[near], kind="stable")][:SPREAD_POINTS - 1]
        idx[i, 1:1 + len(near)] = near
        weight[i, :1 + len(near)] = 1.0
    return idx, weight


def _cloud_ids(points: np.ndarray) -> np.ndarray:
    """(M,) int64: samples with bit-identical clouds (M, N, 3) share an id (0, 1, ...).

    The collector labels many actions from one settled pile, so most samples share their
    observation; a batch then needs one forward pass per distinct cloud, not per sample.
    """
    ids = np.empty(len(points), dtype=np.int64)
    seen: dict[tuple[int, bytes], int] = {}
    for i, cloud in enumerate(points):
        raw = np.ascontiguousarray(cloud).tobytes()
        ids[i] = seen.setdefault((zlib.crc32(raw), raw[:64]), len(seen))
    return ids


def cloud_batches(
    cloud_ids: np.ndarray, batch_size: int, generator: torch.Generator
) -> list[list[int]]:
    """An epoch of batches (sample indices) that keep each cloud's samples together.

    Clouds come in a random order (``generator``), and each batch takes whole clouds until
    it holds ``batch_size`` samples or more (a cloud with more samples than that forms
    its own batch). Every sample appears once.
    """
    clouds = np.unique(cloud_ids)
    order = clouds[torch.randperm(len(clouds), generator=generator).numpy()]
    # Sample indices grouped by cloud in one sort (stable: index order within a cloud).
    by_cloud = np.argsort(cloud_ids, kind="stable")
    bounds = np.searchsorted(cloud_ids[by_cloud], clouds)
    ends = np.append(bounds[1:], len(by_cloud))
    members = {int(c): by_cloud[lo:hi].tolist() for c, lo, hi in zip(clouds, bounds, ends)}
    batches, current = [], []
    for c in order:
        current.extend(members[int(c)])
        if len(current) >= batch_size:
            batches.append(current)
            current = []
    if current:
        batches.append(current)
    return batches


class ShardDataset(Dataset):
    """The samples of a dataset directory that module ``kind`` learns from.

    Items are dicts of tensors: ``points`` (N, 3) float32, ``label`` () float32, ``index`` ()
    int64 (the supervised point: ``action_index`` for retrieval, ``pick_index`` for pick,
    ``place_index`` for place) and, for place, ``pick_index`` () int64 (the condition).

    The split is by pile: ``val`` holds the piles drawn by :func:`pile_in_val` (at least one
    when there are two or more piles). ``scene`` keeps one scene only. Unlabelled adaptation
    samples (label 255) raise :class:`DataError` unless ``require_labels=False``; label them
    with :meth:`set_labels`. Everything is loaded into memory up front (float32 clouds:
    48 KiB per 4096-point sample, twice that for adaptation samples).

    ``label_radius`` > 0 (m) also gives each item ``spread_index`` (K,) int64 and
    ``spread_weight`` (K,) float32: the supervised point and the cloud points of the same
    garment within that distance of it (the nearest :data:`SPREAD_POINTS` of them), weight 1,
    padded with weight 0. A grasp there attaches nearly the same particles (the gripper
    takes everything within its ``grasp_radius``), so its outcome is nearly the same; the
    trainer spreads the label over them. Held-out metrics still read the one point.
    """

    def __init__(
        self,
        root: os.PathLike | str,
        kind: ModuleKind | str,
        split: DataSplit | str = DataSplit.TRAIN,
        val_fraction: float = 0.1,
        seed: int = 0,
        *,
        scene: str | None = None,
        require_labels: bool = True,
        label_radius: float = 0.0,
    ) -> None:
        self.root = pathlib.Path(root)
        self.kind = ModuleKind.parse(kind)
        self.split = DataSplit(split)
        if not 0.0 <= val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
        self.sample_kind = SampleKind.for_module(self.kind)
        keys = FIELDS[self.sample_kind]
        arrays, _, self.num_points = load_dirs(dataset_dirs(self.root), keys, self.sample_kind)
        n = len(arrays["label"])
        keep = np.ones(n, dtype=bool)
        if scene is not None:
            keep &= arrays["scene"] == scene
            if not keep.any():
                found = sorted(set(arrays["scene"].tolist()))
                raise DataError(f"{self.root}: no samples of scene {scene!r}; scenes: {found}")
        if self.split is not DataSplit.ALL:
            val = _val_mask(arrays["scene"][keep], arrays["pile_seed"][keep], val_fraction, seed)
            sub = val if self.split is DataSplit.VAL else ~val
            idx = np.flatnonzero(keep)[sub]
        else:
            idx = np.flatnonzero(keep)
        self.arrays = {k: v[idx] for k, v in arrays.items()}
        if require_labels and self.num_unlabelled:
            raise DataError(
                f"{self.root}: {self.num_unlabelled} adaptation samples are "
                "unlabelled; label them with a retrieval checkpoint first"
            )
        self.cloud_ids = _cloud_ids(self.arrays["points"])
        self._target = {
            ModuleKind.RETRIEVAL: "action_index",
            ModuleKind.PICK: "pick_index",
            ModuleKind.PLACE: "place_index",
        }[self.kind]
        if not (np.isfinite(label_radius) and 0.0 <= label_radius < 0.2):
            raise ValueError(f"label_radius must be in [0, 0.2) m, got {label_radius}")
        self.label_radius = float(label_radius)
        self.spread = (spread_points(self.arrays["points"], self.arrays["garment_ids"],
                                     self.arrays[self._target], self.label_radius)
                       if self.label_radius > 0 else None)

    def __len__(self) -> int:
        return len(self.arrays["label"])

    @property
    def num_unlabelled(self) -> int:
        return int((self.arrays["label"] == UNLABELLED).sum())

    def set_labels(
        self,
        labels: np.ndarray,
        p_high_before: np.ndarray | None = None,
        p_high_after: np.ndarray | None = None,
    ) -> None:
        """Replace the (in-memory) labels, e.g. with the margin rule's."""
        labels = np.asarray(labels, dtype=np.uint8)
        if labels.shape != (len(self),) or not np.isin(labels, (0, 1)).all():
            raise ValueError(f"labels must be ({len(self)},) of 0/1")
        self.arrays["label"] = labels
        if p_high_before is not None:
            self.arrays["p_high_before"] = np.asarray(p_high_before, dtype=np.float32)
        if p_high_after is not None:
            self.arrays["p_high_after"] = np.asarray(p_high_after, dtype=np.float32)

    def summary(self) -> dict[str, Any]:
        """Plain-data description (stored in checkpoints)."""
        lab = collections.Counter(int(v) for v in self.arrays["label"])
        return {
            "root": str(self.root),
            "kind": self.kind.value,
            "split": self.split.value,
            "num_samples": len(self),
            "num_points": self.num_points,
            "num_piles": len(
                {(s, int(p)) for s, p in zip(self.arrays["scene"], self.arrays["pile_seed"])}
            ),
            "scenes": dict(collections.Counter(self.arrays["scene"].tolist())),
            "labels": {str(k): v for k, v in sorted(lab.items())},
        }

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        a = self.arrays
        item = {
            "points": torch.from_numpy(a["points"][i]),
            "label": torch.tensor(float(a["label"][i])),
            "index": torch.tensor(int(a[self._target][i])),
            "cloud": torch.tensor(int(self.cloud_ids[i])),
        }
        if self.kind is ModuleKind.PLACE:
            item["pick_index"] = torch.tensor(int(a["pick_index"][i]))
        if self.spread is not None:
            item["spread_index"] = torch.from_numpy(self.spread[0][i])
            item["spread_weight"] = torch.from_numpy(self.spread[1][i])
        return item


# --------------------------------------------------------------------------- stats CLI


def _kind_groups(root: pathlib.Path) -> list[list[pathlib.Path]]:
    """The dataset directories under ``root`` grouped by sample kind (a collector's output
    holds a retrieval and an adaptation dataset side by side)."""
    groups: dict[str, list[pathlib.Path]] = {}
    for d in dataset_dirs(root):
        groups.setdefault(str(read_manifest(d).get("sample_kind")), []).append(d)
    return list(groups.values())


def choice_headroom(points: np.ndarray, garment_ids: np.ndarray, action_index: np.ndarray,
                    label: np.ndarray, pile_seed: np.ndarray) -> dict[str, Any]:
    """How much choosing the garment could gain in the retrievals of a dataset: over the
    clouds on which actions on two or more garments were tried (and labelled), the
    success of all tried actions against that of each cloud's best tried garment (its
    actions' mean success), for every such cloud and for each pile's full cloud (the one
    showing the most garments, before any was retrieved). The best garment is picked
    from a few tries each, so it reads high by chance as well: an upper bound, not what a
    policy can reach; equal figures say the data holds nothing to choose between.

    Args:
        points: (M, N, 3) the samples' clouds, m.
        garment_ids: (M, N) garment of each point.
        action_index: (M,) the acted-on point.
        label: (M,) 1 success, 0 failure, else unlabelled.
        pile_seed: (M,) the pile each sample comes from.
    """
    ids = _cloud_ids(points)
    target = np.asarray(garment_ids)[np.arange(len(ids)), np.asarray(action_index)]
    shown = np.array([len(np.unique(g)) for g in garment_ids])
    full = {}
    for i in range(len(ids)):  # per pile, its cloud showing the most garments
        best = full.get(int(pile_seed[i]))
        if best is None or shown[i] > shown[best]:
            full[int(pile_seed[i])] = i
    full_clouds = {int(ids[i]) for i in full.values()}
    rows = {"all": ([], []), "full": ([], [])}
    labelled = (label == 0) | (label == 1)
    for cloud in np.unique(ids):
        m = (ids == cloud) & labelled
        garments = np.unique(target[m])
        if len(garments) < 2:
            continue
        best = max(float(label[m & (target == g)].mean()) for g in garments)
        for which in ("all", "full") if int(cloud) in full_clouds else ("all",):
            rows[which][0].append(float(label[m].mean()))
            rows[which][1].append(best)
    out = {}
    for which, (tried, best) in rows.items():
        out[which] = {"clouds": len(tried),
                      "tried_success": round(float(np.mean(tried)), 4) if tried else None,
                      "best_garment_success": round(float(np.mean(best)), 4) if best else None}
    return out


def dataset_stats(root: os.PathLike | str,
                  dirs: Sequence[pathlib.Path] | None = None) -> dict[str, Any]:
    """Counts per scene, label balance, failure reasons and category mix, and for
    retrieval samples the choice headroom (:func:`choice_headroom`, from their clouds)."""
    dirs = list(dirs) if dirs is not None else dataset_dirs(pathlib.Path(root))
    keys = ("label", "scene", "pile_seed", "reason", "categories")
    kind = SampleKind(read_manifest(dirs[0])["sample_kind"]) if dirs else None
    if kind is SampleKind.RETRIEVAL:
        keys += ("points", "garment_ids", "action_index")
    a, kind, npts = load_dirs(dirs, keys, None)
    per_scene: dict[str, dict[str, Any]] = {}
    for scene in sorted(set(a["scene"].tolist())):
        m = a["scene"] == scene
        lab = a["label"][m]
        cats = collections.Counter(c for row in a["categories"][m] for c in row if c)
        per_scene[scene] = {
            "samples": int(m.sum()),
            "piles": len(set(a["pile_seed"][m].tolist())),
            "success": int((lab == 1).sum()),
            "failure": int((lab == 0).sum()),
            "unlabelled": int((lab == UNLABELLED).sum()),
            "reasons": dict(collections.Counter(r for r in a["reason"][m].tolist() if r)),
            "categories": dict(sorted(cats.items())),
        }
        if kind is SampleKind.RETRIEVAL:
            per_scene[scene]["choice_headroom"] = choice_headroom(
                a["points"][m], a["garment_ids"][m], a["action_index"][m], lab,
                a["pile_seed"][m])
    return {
        "root": str(root),
        "sample_kind": kind.value,
        "num_points": npts,
        "num_samples": len(a["label"]),
        "directories": len(dirs),
        "scenes": per_scene,
    }


def _print_stats(st: Mapping[str, Any]) -> None:
    print(
        f"{st['root']}: {st['num_samples']} {st['sample_kind']} samples of "
        f"{st['num_points']}-point clouds in {st['directories']} director"
        f"{'y' if st['directories'] == 1 else 'ies'}"
    )
    for scene, s in st["scenes"].items():
        labelled = s["success"] + s["failure"]
        rate = f"{s['success'] / labelled:.1%}" if labelled else "n/a"
        print(
            f"  {scene}: {s['samples']} samples, {s['piles']} piles, success {s['success']} /"
            f" failure {s['failure']} (success rate {rate})"
            + (f", unlabelled {s['unlabelled']}" if s["unlabelled"] else "")
        )
        if s["reasons"]:
            print(
                "    failure reasons: "
                + ", ".join(f"{k} {v}" for k, v in sorted(s["reasons"].items()))
            )
        for which, h in s.get("choice_headroom", {}).items():
            if h["clouds"]:
                what = "full piles' clouds" if which == "full" else "clouds"
                print(f"    choice headroom, {h['clouds']} {what} with 2+ garments tried: "
                      f"success {h['tried_success']:.3f} over all tried, "
                      f"{h['best_garment_success']:.3f} for the best tried garment")
        print(
            "    category mix (garments over samples): "
            + (", ".join(f"{k} {v}" for k, v in s["categories"].items()) or "none")
        )


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import parse_command_line
    from taichi_garment.validation import ArgumentParser

    p = ArgumentParser(
        prog="python -m affordance.dataset", description="Inspect an affordance dataset directory."
    )
    # Subcommand parsers of the same class: their errors are one line too.
    sub = p.add_subparsers(dest="command", required=True, parser_class=ArgumentParser)
    st = sub.add_parser("stats", help="counts per scene, label balance, category mix")
    st.add_argument("dir", help="dataset directory (or a root of per-worker directories)")
    st.add_argument("--json", action="store_true", help="print the stats as JSON")
    args, status = parse_command_line(p, argv)
    if args is None:
        return status
    try:
        groups = _kind_groups(pathlib.Path(args.dir))
        stats = [dataset_stats(g[0] if len(groups) > 1 and len(g) == 1 else args.dir, g)
                 for g in groups]
    except DataError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.json:  # one object, or one per sample kind for a collector's output
        print(json.dumps(stats[0] if len(stats) == 1 else stats, indent=1))
    else:
        for st_ in stats:
            _print_stats(st_)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
