"""Offline training of the retrieval, pick and place affordance modules (BCE, as the paper).

CLI::

    python -m affordance.train --module retrieval --data DIR [--scene S] [--epochs E]
        [--batch-size B] [--out DIR] [--resume] [--seed S] [--device cpu|cuda]

Supervision: retrieval, the score at ``action_index``; pick, the score at ``pick_index``;
place, the score at ``place_index`` given ``pick_index``. Adaptation data without labels is
labelled with ``--retrieval-checkpoint`` by the margin rule (:class:`~.modules.MarginRule`)
at that model's calibrated ``P_high`` threshold (``--paper-threshold``: the paper's 0.9); a
pick-and-place that the judge failed (its garment thrown out of the pile or on the floor,
another dragged out) is labelled 0 whatever the margin says.

Pick labels are the paper's: the pick executed with the place module's best place point
(``affordance.collect --place-checkpoint``, a second collection pass once a place module
exists). Training the pick module on random-place data (the first pass) needs
``--random-place-pick``: it labels a pick by a random place's gain, which is not the
paper's label and is not measured to help.

Retrieval training calibrates the ``P_high`` threshold on the held-out piles each epoch
(:func:`~.modules.calibrate_high_threshold`: the lowest score above which held-out
retrievals succeed with 90 % precision) and stores it in the checkpoint.
Defaults follow the paper: Adam lr 8e-4, weight decay 1e-4, batch 128 (place 64), 120 epochs
for retrieval and 80 for pick/place.

Every epoch writes ``last.pt`` (and ``best.pt`` on a new lowest held-out loss, with the
held-out calibration curve of that model: ``calibration.json`` / ``calibration.png``),
``metrics.csv`` and ``curve.png`` into ``--out``; ``--resume`` continues from ``last.pt`` with
its optimizer state up to ``--epochs`` in total. The same loop serves code: :func:`train` (a dataset
directory) and :func:`train_arrays` (in-memory arrays, e.g. an online stage).
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import enum
import io
import math
import os
import pathlib
import sys
import time
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader, Dataset
from tqdm import tqdm

from taichi_garment.atomic import atomic_write

from .checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from .data import DataError, PlaceSource, check_samples, place_sources
from .dataset import DataSplit, ShardDataset, cloud_batches
from .modules import (
    PAPER_CALIBRATION_PRECISION,
    PAPER_HIGH_THRESHOLD,
    AffordanceModel,
    HighThreshold,
    MarginRule,
    ModuleKind,
    ScoreConfig,
    build_model,
    calibrate_high_threshold,
    config_class,
    high_affordance_ratio,
)
from .progress import LOG, Progress, format_auroc, log_to_stderr

__all__ = [
    "Device",
    "ModelSize",
    "TrainConfig",
    "TrainResult",
    "TrainError",
    "ArrayData",
    "check_train_inputs",
    "train",
    "train_arrays",
    "fit",
    "validate",
    "binary_metrics",
    "auroc",
    "reliability",
    "choice_success",
    "label_adaptation",
    "margin_rule_for",
    "main",
]

PAPER_EPOCHS = {ModuleKind.RETRIEVAL: 120, ModuleKind.PICK: 80, ModuleKind.PLACE: 80}
# The place module runs two encoders per sample, hence half the batch.
PAPER_BATCH = {ModuleKind.RETRIEVAL: 128, ModuleKind.PICK: 128, ModuleKind.PLACE: 64}
CSV_FIELDS = ("epoch", "step", "train_loss", "val_loss", "val_accuracy", "val_precision",
              "val_recall", "val_auroc", "val_chosen_success", "val_tried_success",
              "val_choice_clouds", "lr", "epoch_time_s", "train_samples_per_s")


class TrainError(RuntimeError):
    """A training run that cannot start (bad output directory, device, labels)."""


class Device(enum.Enum):
    CPU = "cpu"
    CUDA = "cuda"


class ModelSize(enum.Enum):
    PAPER = "paper"
    SMALL = "small"  # CPU-sized experiments
    TINY = "tiny"  # for tests and smoke runs

    def config(self, kind: ModuleKind) -> ScoreConfig:
        cls = config_class(kind)
        if self is ModelSize.PAPER:
            return cls()
        return cls.small() if self is ModelSize.SMALL else cls.tiny()


@dataclasses.dataclass(frozen=True)
class TrainConfig:
    module: ModuleKind = ModuleKind.RETRIEVAL
    data: str | None = None  # dataset directory; None with train_arrays
    out: str = "runs/affordance"
    scene: str | None = None
    epochs: int | None = None  # total; None: the paper's (120 retrieval, 80 pick/place)
    batch_size: int | None = None  # None: the paper's (128, place 64)
    lr: float = 8e-4
    weight_decay: float = 1e-4
    val_fraction: float = 0.1
    seed: int = 0
    device: Device = Device.CPU
    resume: bool = False
    model_size: ModelSize = ModelSize.PAPER
    init_from: str | None = None  # start from these weights (not their optimizer)
    retrieval_checkpoint: str | None = None  # labels adaptation data by the margin rule
    margin: MarginRule = MarginRule()
    paper_threshold: bool = False  # margin labels at the paper's 0.9, not the calibrated one
    random_place_pick: bool = False  # allow pick labels from random-place data
    # the retrieval precision that defines "high"
    calibration_precision: float = PAPER_CALIBRATION_PRECISION
    # m: spread each label over the cloud points of the same garment this close to the
    # supervised point (ShardDataset); 0: the paper's one point
    label_radius: float = 0.0
    progress: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "module", ModuleKind.parse(self.module))
        set_(self, "device", Device(self.device))
        set_(self, "model_size", ModelSize(self.model_size))
        if isinstance(self.margin, Mapping):
            set_(self, "margin", MarginRule(**self.margin))
        if self.epochs is None:
            set_(self, "epochs", PAPER_EPOCHS[self.module])
        if self.batch_size is None:
            set_(self, "batch_size", PAPER_BATCH[self.module])
        if self.epochs < 1:
            raise ValueError(f"epochs must be >= 1, got {self.epochs}")
        if self.batch_size < 1:
            raise ValueError(f"batch size must be >= 1, got {self.batch_size}")
        if not self.lr > 0 or self.weight_decay < 0:
            raise ValueError(f"need lr > 0 and weight decay >= 0, got {self.lr}, "
                             f"{self.weight_decay}")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val fraction must be in [0, 1), got {self.val_fraction}")
        if not (math.isfinite(self.label_radius) and 0.0 <= self.label_radius < 0.2):
            raise ValueError(f"label radius must be in [0, 0.2) m, got {self.label_radius}")
        if not 0.0 < self.calibration_precision < 1.0:
            raise ValueError(f"calibration precision must be in (0, 1), got "
                             f"{self.calibration_precision}")

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d.update(module=self.module.value, device=self.device.value,
                 model_size=self.model_size.value)
        return d


@dataclasses.dataclass
class TrainResult:
    out_dir: pathlib.Path
    last_checkpoint: pathlib.Path
    best_checkpoint: pathlib.Path | None
    epoch: int  # epochs completed in total (resumed ones included)
    step: int
    history: list[dict[str, float]]
    model: AffordanceModel


@dataclasses.dataclass(frozen=True)
class ArrayData:
    """In-memory samples: ``points`` (M, N, 3), ``labels`` (M,) 0/1, ``index`` (M,) the
    supervised point, ``pick_index`` (M,) for the place module."""

    points: np.ndarray
    labels: np.ndarray
    index: np.ndarray
    pick_index: np.ndarray | None = None

    def __post_init__(self) -> None:
        m = len(self.points)
        if np.ndim(self.points) != 3 or np.shape(self.points)[2] != 3:
            raise ValueError(f"points must be (M, N, 3), got {np.shape(self.points)}")
        for name in ("labels", "index") + (("pick_index",) if self.pick_index is not None
                                           else ()):
            if np.shape(getattr(self, name)) != (m,):
                raise ValueError(f"{name} must be ({m},), got {np.shape(getattr(self, name))}")
        check_samples({"points": self.points, "label": self.labels, "action_index": self.index,
                       **({} if self.pick_index is None else {"pick_index": self.pick_index})},
                      "training arrays", labels=(0, 1))


class _ArrayDataset(Dataset):
    def __init__(self, d: ArrayData) -> None:
        self.points = torch.as_tensor(np.asarray(d.points, dtype=np.float32))
        self.labels = torch.as_tensor(np.asarray(d.labels, dtype=np.float32))
        self.index = torch.as_tensor(np.asarray(d.index, dtype=np.int64))
        self.pick = None if d.pick_index is None else torch.as_tensor(
            np.asarray(d.pick_index, dtype=np.int64))

    def __len__(self) -> int:
        return len(self.labels)

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        item = {"points": self.points[i], "label": self.labels[i], "index": self.index[i]}
        if self.pick is not None:
            item["pick_index"] = self.pick[i]
        return item

    def summary(self) -> dict[str, Any]:
        return {"source": "arrays", "num_samples": len(self),
                "positives": int(self.labels.sum().item())}


# --------------------------------------------------------------------------- metrics


def auroc(scores: np.ndarray, labels: np.ndarray) -> float:
    """Area under the ROC curve: the probability that a random positive outscores a random
    negative (ties count half), the Mann-Whitney U from average ranks
    (``scipy.stats.rankdata``). NaN when a class is missing."""
    from scipy.stats import rankdata

    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    n_pos, n_neg = int(y.sum()), int((~y).sum())
    if n_pos == 0 or n_neg == 0:
        return float("nan")
    ranks = rankdata(s, method="average")
    return float((ranks[y].sum() - n_pos * (n_pos + 1) / 2.0) / (n_pos * n_neg))


def binary_metrics(scores: np.ndarray, labels: np.ndarray, threshold: float = 0.5
                   ) -> dict[str, float]:
    """Accuracy, precision, recall (at ``threshold``) and AUROC; NaN where undefined."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    if len(s) == 0:
        return {k: float("nan") for k in ("accuracy", "precision", "recall", "auroc")}
    pred = s > threshold
    tp = int((pred & y).sum())
    return {
        "accuracy": float((pred == y).mean()),
        "precision": tp / int(pred.sum()) if pred.any() else float("nan"),
        "recall": tp / int(y.sum()) if y.any() else float("nan"),
        "auroc": auroc(s, y),
    }


def reliability(scores: np.ndarray, labels: np.ndarray, bins: int = 10) -> dict[str, Any]:
    """The calibration curve of held-out scores: ``bins`` equal-width score bins over
    [0, 1], each with its sample count, mean score and observed success rate (None when
    empty), and the expected calibration error (count-weighted |rate - mean score|; NaN
    without samples)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel().astype(np.float64)
    which = np.clip((s * bins).astype(np.int64), 0, bins - 1)
    rows, ece = [], 0.0
    for b in range(bins):
        m = which == b
        n = int(m.sum())
        rows.append({"lo": b / bins, "hi": (b + 1) / bins, "count": n,
                     "mean_score": float(s[m].mean()) if n else None,
                     "success_rate": float(y[m].mean()) if n else None})
        if n:
            ece += n * abs(float(y[m].mean()) - float(s[m].mean()))
    return {"bins": rows, "num_samples": len(s),
            "ece": ece / len(s) if len(s) else float("nan")}


def choice_success(scores: np.ndarray, labels: np.ndarray, clouds: np.ndarray
                   ) -> dict[str, float]:
    """What choosing by score gains over choosing at random, on held-out labels alone.

    Each cloud with two or more labelled actions is one observation with the outcomes of
    several actions tried from the same snapshot (dense counterfactual labels). Over those
    clouds: ``chosen_success``, the mean label of each cloud's highest-scored action (ties
    averaged), and ``tried_success``, the mean of each cloud's mean label (a random choice
    among the same actions); ``choice_clouds`` counts them. A paired estimate of what a
    greedy policy gains over random, restricted to the actions tried (NaN without such
    clouds)."""
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels, dtype=np.float64).ravel()
    c = np.asarray(clouds).ravel()
    chosen, tried = [], []
    for cloud in np.unique(c):
        m = c == cloud
        if m.sum() < 2:
            continue
        best = s[m] == s[m].max()
        chosen.append(y[m][best].mean())
        tried.append(y[m].mean())
    if not chosen:
        return {"chosen_success": float("nan"), "tried_success": float("nan"),
                "choice_clouds": 0}
    return {"chosen_success": float(np.mean(chosen)), "tried_success": float(np.mean(tried)),
            "choice_clouds": len(chosen)}


# --------------------------------------------------------------------------- loop pieces


def _device(d: Device) -> torch.device:
    if d is Device.CUDA and not torch.cuda.is_available():
        raise TrainError("--device cuda requested but torch finds no CUDA device")
    return torch.device(d.value)


def _batch_logits(model: AffordanceModel, batch: Mapping[str, torch.Tensor],
                  device: torch.device, *, spread: bool = False
                  ) -> tuple[torch.Tensor, torch.Tensor]:
    """Logit at each sample's supervised point, and its label.

    Samples that share a cloud (``batch["cloud"]``) share one encoder pass. ``spread`` (and
    a batch with ``spread_index``): logits (B, K) at each sample's spread points, for
    :func:`_loss`.
    """
    points = batch["points"]
    pick = batch.get("pick_index")
    pick = None if pick is None else pick.to(device)
    idx = batch["index"].to(device)
    label = batch["label"].to(device).float()
    cloud = batch.get("cloud")
    clouds = None
    if cloud is not None:
        _, first, inverse = _unique_first(cloud)
        if len(first) < len(cloud):
            points, clouds = points[first], inverse.to(device)
    logits = model.logits(points.to(device, non_blocking=True), pick, clouds)
    if spread and "spread_index" in batch:
        return logits.gather(1, batch["spread_index"].to(device)), label
    return logits.gather(1, idx.view(-1, 1)).squeeze(1), label


def _loss(logit: torch.Tensor, label: torch.Tensor,
          weight: torch.Tensor | None) -> torch.Tensor:
    """BCE over the batch; with spread points (``logit`` (B, K), ``weight`` (B, K)), each
    sample's the mean over its points, so that a sample weighs the same however many
    points it spreads to."""
    if weight is None:
        return F.binary_cross_entropy_with_logits(logit, label)
    per_point = F.binary_cross_entropy_with_logits(
        logit, label.view(-1, 1).expand_as(logit), reduction="none")
    return ((per_point * weight).sum(1) / weight.sum(1)).mean()


def _unique_first(ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Unique values of ``ids`` (B,), the index of each one's first occurrence, and the
    position of each element in the unique values."""
    values, inverse = torch.unique(ids, return_inverse=True)
    first = torch.full((len(values),), len(ids), dtype=torch.long)
    first.scatter_reduce_(0, inverse, torch.arange(len(ids)), reduce="amin")
    return values, first, inverse


@torch.no_grad()
def held_out_scores(model: AffordanceModel, dataset: Dataset, batch_size: int,
                     device: torch.device) -> tuple[np.ndarray, np.ndarray, float]:
    """Scores and labels of every sample of ``dataset``, and the summed BCE."""
    model.eval()
    scores, labels, loss_sum = [], [], 0.0
    for batch in DataLoader(dataset, batch_size=batch_size, shuffle=False):
        logit, label = _batch_logits(model, batch, device)
        loss_sum += F.binary_cross_entropy_with_logits(logit, label, reduction="sum").item()
        scores.append(torch.sigmoid(logit).cpu().numpy())
        labels.append(label.cpu().numpy())
    if not scores:
        return np.zeros(0), np.zeros(0), 0.0
    return np.concatenate(scores), np.concatenate(labels), loss_sum


def validate(model: AffordanceModel, dataset: Dataset, batch_size: int,
             device: torch.device | str = "cpu") -> dict[str, float]:
    """Held-out loss and :func:`binary_metrics` (model left in eval mode)."""
    scores, labels, loss_sum = held_out_scores(model, dataset, batch_size,
                                                torch.device(device))
    if len(scores) == 0:
        return {"loss": float("nan"), **binary_metrics(scores, labels)}
    return {"loss": loss_sum / len(scores), **binary_metrics(scores, labels)}


@torch.no_grad()
def label_adaptation(dataset: ShardDataset, retrieval: AffordanceModel, rule: MarginRule,
                     batch_size: int = 16, device: torch.device | str = "cpu") -> None:
    """Label every adaptation sample of ``dataset`` by the margin rule on ``P_high`` of the
    retrieval map before (``points``) and after (``points_after``) the pick-and-place; a
    pick-and-place the judge failed is labelled 0."""
    from scenes.judge import ADAPTATION_FAILURES

    device = torch.device(device)
    retrieval.to(device).eval()
    a = dataset.arrays
    before, after = [], []
    for i in range(0, len(dataset), batch_size):
        for src, dst in ((a["points"], before), (a["points_after"], after)):
            pts = torch.from_numpy(src[i:i + batch_size]).to(device)
            dst.append(high_affordance_ratio(retrieval(pts), rule.high_threshold).cpu())
    pb, pa = torch.cat(before), torch.cat(after)
    labels = rule.label(pb, pa).numpy().astype(np.uint8)
    failed = np.isin(a["reason"], [r.value for r in ADAPTATION_FAILURES])
    labels[failed] = 0  # thrown out or dragged others: no gain in P_high makes up for it
    dataset.set_labels(labels, pb.numpy(), pa.numpy())


def margin_rule_for(cfg: TrainConfig, retrieval: AffordanceModel) -> MarginRule:
    """The margin rule at the retrieval model's calibrated threshold (the paper's 0.9 with
    ``cfg.paper_threshold`` or an uncalibrated model)."""
    cal = retrieval.calibration
    if cfg.paper_threshold or cal is None:
        return cfg.margin
    return dataclasses.replace(cfg.margin, high_threshold=cal.high_threshold)


def _write_csv(path: pathlib.Path, history: Sequence[Mapping[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, extrasaction="ignore")
    w.writeheader()
    w.writerows(history)
    data = buf.getvalue().encode()
    atomic_write(path, lambda f: f.write(data))


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    return buf.getvalue()


def _write_calibration(out: pathlib.Path, curve: Mapping[str, Any], title: str) -> None:
    """``calibration.json`` and ``calibration.png``: the held-out reliability curve."""
    import json

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    text = json.dumps(curve, indent=1).encode()
    atomic_write(out / "calibration.json", lambda f: f.write(text))
    full = [b for b in curve["bins"] if b["count"]]
    fig = Figure(figsize=(4.5, 4))
    FigureCanvasAgg(fig)
    ax = fig.subplots()
    ax.plot([0, 1], [0, 1], "--", color="0.6", label="calibrated")
    ax.plot([b["mean_score"] for b in full], [b["success_rate"] for b in full], "o-",
            label=f"held-out (ECE {curve['ece']:.3f})")
    for b in full:
        ax.annotate(str(b["count"]), (b["mean_score"], b["success_rate"]), fontsize=7,
                    textcoords="offset points", xytext=(3, 3))
    ax.set(xlabel="predicted score", ylabel="observed success rate", xlim=(0, 1),
           ylim=(0, 1.02), title=title)
    ax.legend(loc="upper left")
    fig.tight_layout()
    data = _png(fig)
    atomic_write(out / "calibration.png", lambda f: f.write(data))


def _write_curve(path: pathlib.Path, history: Sequence[Mapping[str, float]],
                 title: str) -> None:
    # The object API, not pyplot: no global backend switch, safe in any host process.
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    ep = [h["epoch"] for h in history]
    fig = Figure(figsize=(9, 3.5))
    FigureCanvasAgg(fig)
    ax1, ax2 = fig.subplots(1, 2)
    ax1.plot(ep, [h["train_loss"] for h in history], "o-", label="train")
    ax1.plot(ep, [h["val_loss"] for h in history], "o-", label="held-out")
    ax1.set(xlabel="epoch", ylabel="BCE loss", title=title)
    ax1.legend()
    for key in ("val_accuracy", "val_auroc", "val_precision", "val_recall"):
        ax2.plot(ep, [h[key] for h in history], "o-", label=key[4:])
    ax2.set(xlabel="epoch", ylim=(0, 1.02), title="held-out")
    ax2.legend()
    fig.tight_layout()
    data = _png(fig)
    atomic_write(path, lambda f: f.write(data))


# --------------------------------------------------------------------------- the loop


def fit(cfg: TrainConfig, train_set: Dataset, val_set: Dataset | None,
        data_summary: Mapping[str, Any] | None = None) -> TrainResult:
    """Train ``cfg.module`` on ``train_set`` for up to ``cfg.epochs`` epochs in total."""
    out = pathlib.Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    last_path, best_path = out / "last.pt", out / "best.pt"
    device = _device(cfg.device)
    model_cfg = cfg.model_size.config(cfg.module)
    if len(train_set) == 0:
        raise TrainError("no training samples (all piles held out, or an empty scene)")

    torch.manual_seed(cfg.seed)
    model = build_model(cfg.module, model_cfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    done, step, history, best_loss = 0, 0, [], math.inf
    if cfg.resume:
        if not last_path.is_file():
            raise TrainError(f"{last_path}: nothing to resume (no last.pt)")
        loaded, meta = load_checkpoint(last_path, kind=cfg.module, config=model_cfg)
        model.load_state_dict(loaded.state_dict())
        if meta.optimizer_state is None:
            raise CheckpointError(f"{last_path}: no optimizer state to resume from")
        opt.load_state_dict(meta.optimizer_state)
        done, step = meta.epoch, meta.step
        history = list(meta.extra.get("history", []))
        best_loss = float(meta.extra.get("best_loss", math.inf))
    elif last_path.exists():
        raise TrainError(f"{last_path} exists: pass --resume to continue, or pick another --out")
    elif cfg.init_from:
        loaded, _ = load_checkpoint(cfg.init_from, kind=cfg.module, config=model_cfg)
        model.load_state_dict(loaded.state_dict())

    summary = dict(data_summary or {})
    epochs = Progress(max(1, cfg.epochs - done))  # this session's epochs: total and ETA
    for epoch in range(done + 1, cfg.epochs + 1):
        # Seeds from (seed, epoch): a resumed run draws the same batches and dropout masks
        # as an uninterrupted one, with no RNG state in the checkpoint.
        torch.manual_seed(cfg.seed * 100_003 + epoch)
        order = torch.Generator().manual_seed(cfg.seed * 100_003 + epoch)
        cloud_ids = getattr(train_set, "cloud_ids", None)
        if cloud_ids is not None:
            # Whole clouds per batch: one forward pass serves all of a pile's labels.
            loader = DataLoader(train_set, batch_sampler=cloud_batches(
                cloud_ids, cfg.batch_size, order))
        else:
            loader = DataLoader(train_set, batch_size=cfg.batch_size, shuffle=True,
                                generator=order)
        model.train()
        t0, loss_sum, seen = time.perf_counter(), 0.0, 0
        bar = tqdm(loader, desc=f"{cfg.module.value} epoch {epoch}/{cfg.epochs}",
                   disable=not cfg.progress, leave=False)
        for batch in bar:
            logit, label = _batch_logits(model, batch, device, spread=True)
            weight = batch.get("spread_weight")
            loss = _loss(logit, label, None if weight is None else weight.to(device))
            if not torch.isfinite(loss):
                # Diverged (or bad inputs got through): stop before the weights are stepped
                # and before this epoch writes any checkpoint.
                raise TrainError(f"non-finite loss ({loss.item()}) at epoch {epoch}, step "
                                 f"{step + 1}: stopped; no checkpoint of this epoch written "
                                 "(try a lower --lr)")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            loss_sum += loss.item() * len(label)
            seen += len(label)
            bar.set_postfix(loss=f"{loss.item():.4f}")
        train_time = time.perf_counter() - t0
        calibration, scores = None, None
        if val_set is not None and len(val_set):
            scores, labels, loss_sum_val = held_out_scores(model, val_set, cfg.batch_size,
                                                            device)
            val = {"loss": loss_sum_val / len(scores), **binary_metrics(scores, labels)}
            clouds = getattr(val_set, "cloud_ids", None)
            if clouds is not None:
                val.update(choice_success(scores, labels, clouds))
            if cfg.module is ModuleKind.RETRIEVAL:
                # P_high's threshold from held-out piles: the score above which this
                # epoch's model retrieves with the asked precision.
                calibration = calibrate_high_threshold(
                    scores, labels, precision=cfg.calibration_precision)
        else:
            val = {"loss": float("nan"), **binary_metrics(np.zeros(0), np.zeros(0))}
        model.calibration = calibration
        row = {"epoch": epoch, "step": step, "train_loss": loss_sum / seen,
               **{f"val_{k}": v for k, v in val.items()}, "lr": opt.param_groups[0]["lr"],
               "epoch_time_s": time.perf_counter() - t0,
               "train_samples_per_s": seen / train_time,
               "val_high_threshold": _threshold_value(calibration)}
        history.append(row)
        # Best by held-out BCE (a proper score, defined even when a class is missing from a
        # small split); without a held-out split, by training loss.
        score = row["val_loss"] if math.isfinite(row["val_loss"]) else row["train_loss"]
        extra = {"train_config": cfg.to_dict(), "history": history,
                 "best_loss": min(best_loss, score)}
        if score < best_loss:
            best_loss = score
            save_checkpoint(best_path, model, model_cfg, step=step, epoch=epoch,
                            data_summary=summary, metrics=row, extra=extra)
            if scores is not None:  # the best model's held-out calibration curve
                _write_calibration(out, {"epoch": epoch, **reliability(scores, labels)},
                                   f"{cfg.module.value}: held-out, epoch {epoch}")
        save_checkpoint(last_path, model, model_cfg, step=step, epoch=epoch,
                        optimizer_state=opt.state_dict(), data_summary=summary, metrics=row,
                        extra=extra)
        _write_csv(out / "metrics.csv", history)
        _write_curve(out / "curve.png", history, f"{cfg.module.value} affordance")
        done = epoch
        if cfg.progress:
            choice = ""
            if row.get("val_choice_clouds"):
                choice = (f", best-scored of each cloud's tried actions succeeds "
                          f"{row['val_chosen_success']:.3f} against "
                          f"{row['val_tried_success']:.3f} at random "
                          f"({row['val_choice_clouds']} clouds)")
            LOG.info(epochs.step(
                f"epoch {epoch}/{cfg.epochs}: train {row['train_loss']:.4f} val "
                f"{row['val_loss']:.4f} acc {row['val_accuracy']:.3f} auroc "
                f"{format_auroc(row['val_auroc'])}{choice}"))
    return TrainResult(out, last_path, best_path if best_path.exists() else None, done, step,
                       history, model)


def _threshold_value(calibration: HighThreshold | None) -> float:
    if calibration is None or calibration.threshold is None:
        return float("nan")
    return calibration.threshold


# What may change on --resume: how long, where it runs and what it prints.
_RESUMABLE_CHANGES = ("epochs", "out", "resume", "progress", "device", "init_from")


def _check_resume_settings(cfg: TrainConfig, last: pathlib.Path) -> None:
    """A resumed run continues the same training: refuse other settings (one line)."""
    try:
        _, meta = load_checkpoint(last, kind=cfg.module)
    except CheckpointError as e:
        raise TrainError(str(e)) from None
    old = dict(meta.extra.get("train_config") or {})
    new = cfg.to_dict()
    for key in ("data", "retrieval_checkpoint"):  # the same file, however it is spelled
        for d in (old, new):
            if d.get(key):
                d[key] = str(pathlib.Path(d[key]).resolve())
    diff = [f"{k} {old.get(k)!r} -> {v!r}" for k, v in new.items()
            if k not in _RESUMABLE_CHANGES and k in old and old[k] != v]
    if diff:
        raise TrainError(f"--resume with other settings than {last} was trained with "
                         f"({'; '.join(diff)}): give the same ones, or train into another --out")


def check_train_inputs(cfg: TrainConfig, *, online: bool = False) -> None:
    """Every path of ``cfg`` checked before any data is read or any step taken: the output
    folder (not a file, writable, a fresh run does not overwrite ``last.pt``, ``--resume``
    has one), the dataset folder and the checkpoints named. One :class:`TrainError` line."""
    from taichi_garment.validation import CliError, check_output_dir

    if cfg.data:
        data = pathlib.Path(cfg.data)
        if data.is_file():
            raise DataError(f"--data {data} is a file, not a dataset directory (give the "
                            "folder that holds manifest.json)")
        if not data.is_dir():
            raise DataError(f"--data {data}: no such dataset directory")
    out = pathlib.Path(cfg.out)
    try:
        # A folder of files that are not a training run's (no last.pt) is not ours to fill.
        check_output_dir(out, marker="online.pt" if online else "last.pt")
    except CliError as e:
        raise TrainError(str(e)) from None
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise TrainError(f"--out {out}: no permission to write there")
    last = out / "last.pt"
    if online:
        pass  # the online stage writes online.pt, and replaces it
    elif cfg.resume and not last.is_file():
        raise TrainError(f"{last}: nothing to resume (no last.pt)")
    elif cfg.resume:
        _check_resume_settings(cfg, last)
    if not cfg.resume and last.exists():
        raise TrainError(f"{last} exists: pass --resume to continue, or pick another --out")
    for flag, path in (("--init-from", cfg.init_from),
                       ("--retrieval-checkpoint", cfg.retrieval_checkpoint)):
        if path is not None and not pathlib.Path(path).is_file():
            raise TrainError(f"{flag} {path}: no such checkpoint file")


def train(cfg: TrainConfig) -> TrainResult:
    """Train on the dataset directory ``cfg.data`` (split by pile, see ShardDataset)."""
    if not cfg.data:
        raise TrainError("no --data directory given")
    device = _device(cfg.device)  # fail before loading the data
    if cfg.module is ModuleKind.PICK and not cfg.random_place_pick:
        if PlaceSource.RANDOM in place_sources(cfg.data):
            raise TrainError(
                f"{cfg.data}: random-place pick-and-places; pick labels need the place "
                "module's best place (collect --place-checkpoint), or pass "
                "--random-place-pick to label picks by a random place's gain")
    kw = dict(kind=cfg.module, val_fraction=cfg.val_fraction, seed=cfg.seed, scene=cfg.scene,
              require_labels=cfg.retrieval_checkpoint is None)
    train_set = ShardDataset(cfg.data, split=DataSplit.TRAIN, label_radius=cfg.label_radius,
                             **kw)
    val_set = ShardDataset(cfg.data, split=DataSplit.VAL, **kw) if cfg.val_fraction > 0 else None
    if cfg.retrieval_checkpoint:
        if cfg.module is ModuleKind.RETRIEVAL:
            raise TrainError("--retrieval-checkpoint labels pick/place data, not retrieval data")
        retrieval, _ = load_checkpoint(cfg.retrieval_checkpoint, kind=ModuleKind.RETRIEVAL)
        rule = margin_rule_for(cfg, retrieval)
        for ds in (train_set, val_set):
            if ds is not None and len(ds):
                label_adaptation(ds, retrieval, rule, device=device)
    summary = {"train": train_set.summary(), "val": val_set.summary() if val_set else None}
    return fit(cfg, train_set, val_set, summary)


def train_arrays(cfg: TrainConfig, train_data: ArrayData, val_data: ArrayData | None = None
                 ) -> TrainResult:
    """Train on in-memory arrays (``cfg.data`` is ignored)."""
    for d in (train_data, val_data):
        if d is not None and (d.pick_index is None) == cfg.module.conditioned_on_pick:
            need = "required" if cfg.module.conditioned_on_pick else "not used"
            raise ValueError(f"pick_index is {need} for the {cfg.module.value} module")
    train_set = _ArrayDataset(train_data)
    val_set = _ArrayDataset(val_data) if val_data is not None else None
    summary = {"train": train_set.summary(), "val": val_set.summary() if val_set else None}
    return fit(cfg, train_set, val_set, summary)


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    from scenes.cli import (
        CommandParser,
        add_garments_argument,
        add_out_argument,
        add_resolution_argument,
        add_scene_argument,
        add_seed_argument,
        field_default,
    )
    from taichi_garment.validation import float_range, int_range, positive_float

    from .online import OnlineConfig

    def default(name: str, cls: type = TrainConfig):
        return field_default(cls, name)

    p = CommandParser(
        prog="python -m affordance.train",
        description="Train a GarmentPile affordance module (BCE on executed outcomes).")
    p.add_argument("--module", required=True, choices=[k.value for k in ModuleKind])
    p.add_argument("--data", required=True, help="dataset directory (see affordance.data)")
    add_scene_argument(p, required=False, help="train on this scene only (default: all)")
    p.add_argument("--epochs", type=int_range(1),
                   help="total epochs (default 120 retrieval, 80 pick/place)")
    p.add_argument("--batch-size", type=int_range(1), help="default 128 (place 64)")
    add_out_argument(p, default=default("out"), help="output folder")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    add_seed_argument(p, default=default("seed"),
                      help="seed of the initial weights, batches and the pile split "
                           "(default %(default)s)")
    p.add_argument("--device", default=default("device").value,
                   choices=[d.value for d in Device])
    p.add_argument("--lr", type=positive_float(""), default=default("lr"),
                   help="Adam learning rate (default %(default)s)")
    p.add_argument("--weight-decay", type=float_range(0.0, 1.0, ""),
                   default=default("weight_decay"), help="default %(default)s")
    p.add_argument("--val-fraction", type=float_range(0.0, 0.99, ""),
                   default=default("val_fraction"),
                   help="fraction of piles held out (default %(default)s)")
    p.add_argument("--model-size", default=default("model_size").value,
                   choices=[m.value for m in ModelSize])
    p.add_argument("--init-from", help="start from this checkpoint's weights")
    p.add_argument("--retrieval-checkpoint",
                   help="label pick/place data by the margin rule with this retrieval model")
    p.add_argument("--paper-threshold", action="store_true",
                   help=f"margin labels at the paper's fixed P_high threshold "
                        f"{PAPER_HIGH_THRESHOLD} instead of the retrieval checkpoint's "
                        "calibrated one")
    p.add_argument("--label-radius", type=float_range(0.0, 0.19, "m"),
                   default=default("label_radius"),
                   help="spread each label over the points of the same garment within this "
                        "many m of the supervised one (default %(default)s: that point only)")
    p.add_argument("--random-place-pick", action="store_true",
                   help="allow training the pick module on random-place data (not the "
                        "paper's pick label)")
    p.add_argument("--threads", type=int_range(0), default=0,
                   help="torch CPU threads (0: torch's default; 1 is faster on a busy machine)")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    g = p.add_argument_group("online stage (retrieval; needs --scene and --init-from)")
    g.add_argument("--online", action="store_true",
                   help="run the policy in the simulator and train on failures + offline data")
    g.add_argument("--online-rounds", type=int_range(1),
                   default=default("rounds", OnlineConfig))
    g.add_argument("--online-episodes", type=int_range(1),
                   default=default("episodes_per_round", OnlineConfig),
                   help="episodes per round (default %(default)s)")
    g.add_argument("--online-steps", type=int_range(1),
                   default=default("steps_per_round", OnlineConfig),
                   help="optimiser steps per round (default %(default)s)")
    add_garments_argument(g)
    add_resolution_argument(g)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import parse_command_line

    a, status = parse_command_line(_parser(), argv)
    if a is None:
        return status
    if a.threads > 0:
        torch.set_num_threads(a.threads)
    log_to_stderr()
    try:
        cfg = TrainConfig(
            module=a.module, data=a.data, out=str(a.out), scene=a.scene, epochs=a.epochs,
            batch_size=a.batch_size, lr=a.lr, weight_decay=a.weight_decay,
            val_fraction=a.val_fraction, seed=a.seed, device=a.device, resume=a.resume,
            model_size=a.model_size, init_from=a.init_from,
            retrieval_checkpoint=a.retrieval_checkpoint, paper_threshold=a.paper_threshold,
            random_place_pick=a.random_place_pick, label_radius=a.label_radius,
            progress=not a.no_progress)
        check_train_inputs(cfg, online=a.online)  # before any data is read or any step taken
        if a.online:
            return _main_online(a, cfg)
        result = train(cfg)
    except (DataError, CheckpointError, TrainError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"trained {cfg.module.value} to epoch {result.epoch} ({result.step} steps): "
          f"{result.last_checkpoint}")
    return 0


def _main_online(a, cfg: TrainConfig) -> int:
    from .online import OnlineConfig, online_train

    if cfg.module is not ModuleKind.RETRIEVAL:
        raise TrainError("--online trains the retrieval module")
    if not a.scene or not a.init_from:
        raise TrainError("--online needs --scene and --init-from (an offline checkpoint)")
    online = OnlineConfig(scene=a.scene, rounds=a.online_rounds,
                          episodes_per_round=a.online_episodes, steps_per_round=a.online_steps,
                          garments=a.garments, resolution=a.resolution,
                          resolution_scale=a.resolution_scale, seed=a.seed)
    offline = ShardDataset(cfg.data, kind=cfg.module, split=DataSplit.TRAIN,
                           val_fraction=cfg.val_fraction, seed=cfg.seed, scene=cfg.scene)
    held_out = (ShardDataset(cfg.data, kind=cfg.module, split=DataSplit.VAL,
                             val_fraction=cfg.val_fraction, seed=cfg.seed, scene=cfg.scene)
                if cfg.val_fraction > 0 else None)
    result = online_train(cfg.init_from, offline, online, cfg.out, lr=cfg.lr,
                          weight_decay=cfg.weight_decay, progress=print,
                          calibration_set=held_out,
                          calibration_precision=cfg.calibration_precision)
    print(f"online: {len(result.history)} rounds, {result.buffer_size} failures buffered: "
          f"{result.checkpoint}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
