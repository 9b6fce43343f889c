"""The three GarmentPile affordance modules on one PointNet++ backbone.

* :class:`RetrievalAffordance` ``A_retrieve(p | O)``: PointNet++ feature per point -> MLP ->
  sigmoid, trained on the outcome of a retrieval at ``p``.
* :class:`PickAffordance` ``A_pick(p | O)``: the same network shape, trained on whether
  picking at ``p`` (and placing at the place module's best point) improved the scene.
* :class:`PlaceAffordance` ``A_place(p | O, p_pick)``: two encoders; the pick point's feature
  from one is concatenated with every point's feature from the other -> MLP -> sigmoid.

Every model returns ``(B, N)`` scores in [0, 1] from :meth:`AffordanceModel.forward` and the
pre-sigmoid values from :meth:`AffordanceModel.logits` (train on those: BCE-with-logits is
BCE on the sigmoid, without its log(0) overflow). :class:`ModuleKind` names a module;
:func:`build_model` and :func:`config_from_dict` are the registry.

:class:`MarginRule` is the paper's label for an adaptation (pick-and-place): with
``P_high`` the fraction of points whose retrieval affordance is above a threshold (the
paper's 0.9), the action is a success when ``P_high`` after minus before exceeds 0.1, or
``P_high`` after exceeds 0.5.

:func:`calibrate_high_threshold` replaces the fixed 0.9 by the score above which held-out
retrievals succeed with the paper's 90 % precision (:class:`HighThreshold`): the trainer
stores it in the retrieval checkpoint, and the policy and the margin rule use it (the
model's ``calibration``); a model whose scores never pass 0.9 otherwise has ``P_high = 0``
everywhere.
"""

from __future__ import annotations

import dataclasses
import enum
from collections.abc import Mapping
from typing import Any, ClassVar

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .pointnet2 import PointNet2, PointNet2Config, SharedMLP, index_points, square_distance

__all__ = [
    "ModuleKind",
    "ScoreConfig",
    "RetrievalNetConfig",
    "PickConfig",
    "PlaceConfig",
    "AffordanceModel",
    "RetrievalAffordance",
    "PickAffordance",
    "PlaceAffordance",
    "MarginRule",
    "HighThreshold",
    "PAPER_HIGH_THRESHOLD",
    "PAPER_CALIBRATION_PRECISION",
    "calibrate_high_threshold",
    "build_model",
    "config_class",
    "config_from_dict",
    "high_affordance_ratio",
    "snap_to_cloud",
]


class ModuleKind(enum.Enum):
    RETRIEVAL = "retrieval"
    PICK = "pick"
    PLACE = "place"

    @classmethod
    def parse(cls, value: str | ModuleKind) -> ModuleKind:
        """The kind named ``value``; a one-line error listing the valid names otherwise."""
        if isinstance(value, cls):
            return value
        try:
            return cls(str(value).strip().lower())
        except ValueError:
            valid = ", ".join(k.value for k in cls)
            raise ValueError(f"unknown affordance module {value!r}; valid: {valid}") from None

    @property
    def conditioned_on_pick(self) -> bool:
        return self is ModuleKind.PLACE


# --------------------------------------------------------------------------- configs


@dataclasses.dataclass(frozen=True)
class ScoreConfig:
    """A per-point score network: PointNet++ ``encoder`` -> head (``hidden`` units, BN, ReLU,
    ``dropout``) -> 1 logit."""

    kind: ClassVar[ModuleKind] = ModuleKind.RETRIEVAL

    encoder: PointNet2Config = dataclasses.field(default_factory=PointNet2Config)
    hidden: int = 128
    dropout: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.encoder, Mapping):
            object.__setattr__(self, "encoder", PointNet2Config.from_dict(self.encoder))
        if not isinstance(self.encoder, PointNet2Config):
            raise TypeError(f"encoder must be a PointNet2Config, got {type(self.encoder).__name__}")
        if self.hidden <= 0:
            raise ValueError(f"hidden must be > 0, got {self.hidden}")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1), got {self.dropout}")

    @classmethod
    def tiny(cls):
        """Tiny encoder and head, for tests and smoke runs."""
        return cls(encoder=PointNet2Config.tiny(), hidden=32)

    @classmethod
    def small(cls):
        """Small encoder and head (:meth:`PointNet2Config.small`): CPU-sized experiments."""
        return cls(encoder=PointNet2Config.small(), hidden=64)

    def to_dict(self) -> dict[str, Any]:
        return {"encoder": self.encoder.to_dict(), "hidden": self.hidden, "dropout": self.dropout}

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]):
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown {cls.__name__} fields {sorted(unknown)}")
        return cls(**dict(d))


@dataclasses.dataclass(frozen=True)
class RetrievalNetConfig(ScoreConfig):
    kind: ClassVar[ModuleKind] = ModuleKind.RETRIEVAL


@dataclasses.dataclass(frozen=True)
class PickConfig(ScoreConfig):
    kind: ClassVar[ModuleKind] = ModuleKind.PICK


@dataclasses.dataclass(frozen=True)
class PlaceConfig(ScoreConfig):
    """Both encoders (pick-point features and place-point features) use ``encoder``'s sizes."""

    kind: ClassVar[ModuleKind] = ModuleKind.PLACE


# --------------------------------------------------------------------------- helpers


def snap_to_cloud(points: Tensor, query: Tensor) -> Tensor:
    """Index ``(B,)`` of the cloud point nearest to each ``query (B, 3)``."""
    if query.shape != (points.shape[0], 3):
        raise ValueError(f"query points must be (B, 3), got {tuple(query.shape)}")
    q = query.to(points.dtype).unsqueeze(1)
    return square_distance(q, points).squeeze(1).argmin(-1)


def _pick_indices(points: Tensor, pick: Tensor) -> Tensor:
    """Accept the pick as ``(B,)`` indices into the cloud or ``(B, 3)`` points (snapped)."""
    B, N, _ = points.shape
    if pick.dim() == 2 and pick.shape[-1] == 3 and pick.is_floating_point():
        return snap_to_cloud(points, pick)
    if pick.dim() != 1 or pick.shape[0] != B or pick.is_floating_point():
        raise ValueError(f"pick must be (B,) int indices or (B, 3) points, got {tuple(pick.shape)}")
    idx = pick.long()
    if bool(((idx < 0) | (idx >= N)).any()):
        raise ValueError(f"pick index out of range [0, {N})")
    return idx


PAPER_HIGH_THRESHOLD = 0.9
"""The paper's "high" retrieval score: ``P_high`` is the fraction of points above it."""
PAPER_CALIBRATION_PRECISION = 0.9
"""The held-out retrieval precision that a calibrated "high" threshold must reach
(:func:`calibrate_high_threshold`; the paper's 0.9 read as a precision)."""


def high_affordance_ratio(scores: Tensor, threshold: float = PAPER_HIGH_THRESHOLD) -> Tensor:
    """``P_high``: the fraction ``(B,)`` of points whose score exceeds ``threshold``."""
    return (scores > threshold).float().mean(-1)


@dataclasses.dataclass(frozen=True)
class HighThreshold:
    """A retrieval model's calibrated "high" score.

    Attributes:
        threshold: the lowest score above which held-out retrievals succeeded with at least
            ``precision``; None when no score did (the policy then uses the paper's 0.9).
        precision: the precision asked for (the paper's 0.9).
        achieved: the held-out precision above ``threshold`` (None with it).
        support: held-out samples above ``threshold``.
        num_samples: held-out samples it was calibrated on.
    """

    threshold: float | None
    precision: float
    achieved: float | None
    support: int
    num_samples: int

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> HighThreshold:
        return cls(**{f.name: d.get(f.name) for f in dataclasses.fields(cls)})

    @property
    def high_threshold(self) -> float:
        """The threshold to use: the calibrated one, else the paper's."""
        return PAPER_HIGH_THRESHOLD if self.threshold is None else float(self.threshold)


def calibrate_high_threshold(scores, labels, *,
                             precision: float = PAPER_CALIBRATION_PRECISION,
                             min_support: int = 5) -> HighThreshold:
    """The lowest threshold ``t`` such that the retrievals scored above ``t`` succeeded with
    at least ``precision`` and there are at least ``min_support`` of them (fewer would be
    luck). ``scores`` (M,) in [0, 1] and ``labels`` (M,) 0/1 are held-out retrievals.

    Candidate thresholds lie halfway between consecutive distinct scores, so "above t" is
    exactly the set of samples at or above the next higher score."""
    import numpy as np

    if not 0.0 < precision < 1.0:
        raise ValueError(f"precision must be in (0, 1), got {precision}")
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(labels).ravel().astype(bool)
    if s.shape != y.shape:
        raise ValueError(f"scores {s.shape} and labels {y.shape} differ")
    none = HighThreshold(None, precision, None, 0, len(s))
    if len(s) == 0:
        return none
    values = np.unique(s)[::-1]  # distinct scores, highest first
    order = np.argsort(-s, kind="mergesort")
    sorted_s, sorted_y = s[order], y[order]
    # Samples at or above each distinct value, and the successes among them.
    count = np.searchsorted(-sorted_s, -values, side="right")
    hits = np.cumsum(sorted_y)[count - 1]
    prec = hits / count
    ok = np.flatnonzero((prec >= precision) & (count >= min_support))
    if len(ok) == 0:
        return none
    k = int(ok[-1])  # the lowest value that still qualifies
    below = values[k + 1] if k + 1 < len(values) else max(0.0, values[k] - 1e-6)
    return HighThreshold(float((values[k] + below) / 2), precision, float(prec[k]),
                         int(count[k]), len(s))


@dataclasses.dataclass(frozen=True)
class MarginRule:
    """The adaptation label: 1 when ``P_high`` gains more than ``min_gain`` or ends above
    ``min_after`` (the original code's 0.1 and 0.5), ``P_high`` at ``high_threshold``
    (the paper's 0.9, or the retrieval model's calibrated threshold)."""

    high_threshold: float = PAPER_HIGH_THRESHOLD
    min_gain: float = 0.1
    min_after: float = 0.5

    def __post_init__(self) -> None:
        if not 0.0 < self.high_threshold < 1.0:
            raise ValueError(f"high_threshold must be in (0, 1), got {self.high_threshold}")

    def label(self, p_high_before: Tensor, p_high_after: Tensor) -> Tensor:
        return ((p_high_after - p_high_before) > self.min_gain) | (p_high_after > self.min_after)


# --------------------------------------------------------------------------- models


class _Head(nn.Module):
    """Conv1d(k=1) -> BN -> ReLU -> dropout -> Conv1d(k=1) -> logit, as channel-last Linear
    layers (the same maps, one GEMM each on (B*N, C))."""

    def __init__(self, in_dim: int, hidden: int, dropout: float, eps: float) -> None:
        super().__init__()
        self.hidden = SharedMLP(in_dim, (hidden,), eps)
        self.dropout = nn.Dropout(dropout)
        self.out = nn.Linear(hidden, 1)

    def finish(self, h: Tensor) -> Tensor:
        """``h`` = the first layer's GEMM output (see :meth:`SharedMLP.affine`)."""
        return self.out(self.dropout(self.hidden.activate(0, h))).squeeze(-1)

    def forward(self, x: Tensor) -> Tensor:
        w, b = self.hidden.affine(0)
        return self.finish(F.linear(x, w, b))


class AffordanceModel(nn.Module):
    """Base: ``logits(points, pick=None) -> (B, N)``; ``forward`` is its sigmoid.

    ``calibration``: the retrieval model's :class:`HighThreshold` (set by the trainer and
    by ``load_checkpoint``), None when uncalibrated."""

    kind: ClassVar[ModuleKind]
    calibration: HighThreshold | None = None

    def __init__(self, config: ScoreConfig) -> None:
        super().__init__()
        if type(config) is not _REGISTRY[self.kind][1]:
            want = _REGISTRY[self.kind][1].__name__
            raise TypeError(f"{type(self).__name__} needs a {want}, got {type(config).__name__}")
        self.config = config

    def logits(self, points: Tensor, pick: Tensor | None = None,
               clouds: Tensor | None = None) -> Tensor:
        """Per-point logits ``(B, N)``. ``clouds`` ``(B,)`` (training): sample b observes
        ``points[clouds[b]]``, so ``points`` ``(U, N, 3)`` holds each distinct cloud once and
        each is encoded once."""
        raise NotImplementedError

    def forward(self, points: Tensor, pick: Tensor | None = None) -> Tensor:
        return torch.sigmoid(self.logits(points, pick))


class _PointScore(AffordanceModel):
    def __init__(self, config: ScoreConfig) -> None:
        super().__init__(config)
        self.encoder = PointNet2(config.encoder)
        self.head = _Head(self.encoder.feature_dim, config.hidden, config.dropout,
                          config.encoder.bn_eps)

    def logits(self, points: Tensor, pick: Tensor | None = None,
               clouds: Tensor | None = None) -> Tensor:
        if pick is not None:
            raise ValueError(f"the {self.kind.value} module takes no pick point")
        out = self.head(self.encoder(points))
        return out if clouds is None else out[clouds]


class RetrievalAffordance(_PointScore):
    """``A_retrieve(p | O)``: ``(B, N, 3)`` points -> ``(B, N)`` retrieval success scores."""

    kind = ModuleKind.RETRIEVAL


class PickAffordance(_PointScore):
    """``A_pick(p | O)``: ``(B, N, 3)`` points -> ``(B, N)`` pick scores."""

    kind = ModuleKind.PICK


class PlaceAffordance(AffordanceModel):
    """``A_place(p | O, p_pick)``: points ``(B, N, 3)`` and the pick (``(B,)`` indices into the
    cloud, or ``(B, 3)`` points snapped to the nearest cloud point) -> ``(B, N)`` scores."""

    kind = ModuleKind.PLACE

    def __init__(self, config: PlaceConfig) -> None:
        super().__init__(config)
        self.pick_encoder = PointNet2(config.encoder)  # F^1_place: the pick point's feature
        self.place_encoder = PointNet2(config.encoder)  # F^2_place: each candidate's feature
        c = self.place_encoder.feature_dim
        self.head = _Head(2 * c, config.hidden, config.dropout, config.encoder.bn_eps)

    def logits(self, points: Tensor, pick: Tensor | None = None,
               clouds: Tensor | None = None) -> Tensor:
        if pick is None:
            raise ValueError("the place module needs the pick point (index or 3-D point)")
        f_pick_all, f_place = self.pick_encoder(points), self.place_encoder(points)
        if clouds is not None:  # encoded once per distinct cloud, then one row per sample
            points, f_pick_all, f_place = points[clouds], f_pick_all[clouds], f_place[clouds]
        idx = _pick_indices(points, pick)
        f_pick = index_points(f_pick_all, idx.unsqueeze(1)).squeeze(1)  # (B, C)
        # f_place (B, N, C)
        c = f_place.shape[-1]
        # W [f_p; f_pick] = W_a f_p + W_b f_pick: the pick half once per cloud, not per point,
        # and no (B, N, 2C) concatenation.
        w, b = self.head.hidden.affine(0)
        h = F.linear(f_place, w[:, :c]) + F.linear(f_pick, w[:, c:], b).unsqueeze(1)
        return self.head.finish(h)


# --------------------------------------------------------------------------- registry


_REGISTRY: dict[ModuleKind, tuple[type[AffordanceModel], type[ScoreConfig]]] = {
    ModuleKind.RETRIEVAL: (RetrievalAffordance, RetrievalNetConfig),
    ModuleKind.PICK: (PickAffordance, PickConfig),
    ModuleKind.PLACE: (PlaceAffordance, PlaceConfig),
}


def config_class(kind: str | ModuleKind) -> type[ScoreConfig]:
    return _REGISTRY[ModuleKind.parse(kind)][1]


def config_from_dict(kind: str | ModuleKind, d: Mapping[str, Any]) -> ScoreConfig:
    return config_class(kind).from_dict(d)


def build_model(kind: str | ModuleKind, config: ScoreConfig | None = None) -> AffordanceModel:
    """A fresh model of ``kind`` (paper sizes unless ``config`` is given)."""
    k = ModuleKind.parse(kind)
    model_cls, cfg_cls = _REGISTRY[k]
    return model_cls(config if config is not None else cfg_cls())
