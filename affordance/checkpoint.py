"""Affordance-model checkpoints that carry their own config.

A checkpoint is one ``torch.save`` file holding only plain data (so that
``torch.load(weights_only=True)`` can read it: no pickled classes)::

    {"format": "taichi-garment-affordance", "format_version": 1,
     "module": "retrieval" | "pick" | "place", "config": <ScoreConfig.to_dict()>,
     "state_dict": {...}, "step": int, "epoch": int, "optimizer": <state_dict> | None,
     "data_summary": {...}, "metrics": {...}, "extra": {...}, "torch_version": str,
     "calibration": <HighThreshold.to_dict()> | None}

``calibration`` (a retrieval model's calibrated ``P_high`` threshold, see
:func:`~.modules.calibrate_high_threshold`) is optional: checkpoints written before it load
as uncalibrated, and ``load_checkpoint`` sets it as the model's ``calibration``.

Writes are atomic (temp file in the same directory, fsync, ``os.replace``): a crash leaves the
previous checkpoint intact. Every load failure is a :class:`CheckpointError` whose message is
one line naming the file and the problem.
"""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch

from taichi_garment.atomic import atomic_write

from .modules import (
    AffordanceModel,
    HighThreshold,
    ModuleKind,
    ScoreConfig,
    build_model,
    config_from_dict,
)

__all__ = ["CheckpointError", "CheckpointMeta", "save_checkpoint", "load_checkpoint", "FORMAT"]

FORMAT = "taichi-garment-affordance"
FORMAT_VERSION = 1
_REQUIRED = ("format", "format_version", "module", "config", "state_dict", "step", "epoch")


class CheckpointError(RuntimeError):
    """A checkpoint that cannot be used: missing, corrupt, not ours, or not the model asked for."""


@dataclasses.dataclass(frozen=True)
class CheckpointMeta:
    path: str
    kind: ModuleKind
    config: ScoreConfig
    step: int
    epoch: int
    optimizer_state: dict | None
    data_summary: dict
    metrics: dict
    extra: dict
    torch_version: str
    calibration: HighThreshold | None = None


def _fail(path: os.PathLike | str, problem: str) -> CheckpointError:
    line = " ".join(str(problem).split())  # one line, however torch formatted its error
    if len(line) > 300:
        line = line[:297] + "..."
    return CheckpointError(f"{path}: {line}")


def _plain(obj: Any, where: str) -> Any:
    """Numbers, strings, lists and dicts only (numpy scalars converted): what weights_only
    loading accepts, checked at save time rather than discovered at load time."""
    if obj is None or isinstance(obj, (bool, int, float, str)):
        return obj
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, torch.Tensor):
        return obj.detach().cpu()
    if isinstance(obj, Mapping):
        return {str(k): _plain(v, f"{where}.{k}") for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v, f"{where}[{i}]") for i, v in enumerate(obj)]
    raise TypeError(f"{where}: {type(obj).__name__} cannot go in a weights-only checkpoint")


def save_checkpoint(
    path: os.PathLike | str,
    model: AffordanceModel,
    config: ScoreConfig,
    *,
    step: int,
    epoch: int,
    optimizer_state: Mapping | None = None,
    data_summary: Mapping | None = None,
    metrics: Mapping | None = None,
    extra: Mapping | None = None,
    calibration: HighThreshold | None = None,
) -> pathlib.Path:
    """Write ``model`` (of ``config``) atomically to ``path``; returns the path.

    ``extra`` is free-form plain data (the trainer stores its TrainConfig and history there).
    ``calibration``: the retrieval model's calibrated threshold (default: the model's own
    ``calibration``, if any).
    """
    calibration = calibration if calibration is not None else model.calibration
    path = pathlib.Path(path)
    if type(config) is not type(model.config) or config != model.config:
        raise ValueError(f"config does not match the model ({type(model).__name__})")
    payload = {
        "format": FORMAT,
        "format_version": FORMAT_VERSION,
        "module": model.kind.value,
        "config": config.to_dict(),
        "state_dict": {k: v.detach().cpu() for k, v in model.state_dict().items()},
        "step": int(step),
        "epoch": int(epoch),
        "optimizer": _plain(optimizer_state, "optimizer_state"),
        "data_summary": _plain(dict(data_summary or {}), "data_summary"),
        "metrics": _plain(dict(metrics or {}), "metrics"),
        "extra": _plain(dict(extra or {}), "extra"),
        "torch_version": str(torch.__version__),  # TorchVersion is not weights-only loadable
        "calibration": None if calibration is None else _plain(calibration.to_dict(),
                                                               "calibration"),
    }
    atomic_write(path, lambda f: torch.save(payload, f))
    return path


def _first_difference(a: Any, b: Any, where: str = "config") -> str | None:
    if isinstance(a, Mapping) and isinstance(b, Mapping):
        for k in sorted(set(a) | set(b)):
            if k not in a or k not in b:
                return f"{where}.{k} present in only one"
            d = _first_difference(a[k], b[k], f"{where}.{k}")
            if d:
                return d
        return None
    if isinstance(a, (list, tuple)) and isinstance(b, (list, tuple)):
        if len(a) != len(b):
            return f"{where} has {len(a)} entries, expected {len(b)}"
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_difference(x, y, f"{where}[{i}]")
            if d:
                return d
        return None
    return None if a == b else f"{where} is {a!r}, expected {b!r}"


def load_checkpoint(
    path: os.PathLike | str,
    *,
    kind: str | ModuleKind | None = None,
    config: ScoreConfig | None = None,
    map_location: str | torch.device = "cpu",
) -> tuple[AffordanceModel, CheckpointMeta]:
    """Rebuild the model stored at ``path`` (in eval mode) and return it with its metadata.

    ``kind`` / ``config``: what the caller expects; a checkpoint of another module or other
    sizes is a :class:`CheckpointError` instead of a confusing shape error later.
    """
    path = pathlib.Path(path)
    if not path.is_file():
        raise _fail(path, "no such checkpoint file")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except Exception as e:  # torch raises many types for a damaged file; all mean the same
        raise _fail(path, f"not a readable checkpoint ({type(e).__name__}: {e})") from None
    if not isinstance(ckpt, dict) or ckpt.get("format") != FORMAT:
        raise _fail(path, f"not a {FORMAT} checkpoint")
    missing = [k for k in _REQUIRED if k not in ckpt]
    if missing:
        raise _fail(path, f"checkpoint lacks {missing}")
    if ckpt["format_version"] != FORMAT_VERSION:
        raise _fail(
            path, f"format version {ckpt['format_version']}, this code reads {FORMAT_VERSION}"
        )
    try:
        stored_kind = ModuleKind.parse(ckpt["module"])
    except ValueError as e:
        raise _fail(path, str(e)) from None
    if kind is not None and stored_kind is not ModuleKind.parse(kind):
        raise _fail(
            path, f"holds a {stored_kind.value} module, expected {ModuleKind.parse(kind).value}"
        )
    try:
        stored_config = config_from_dict(stored_kind, ckpt["config"])
    except (TypeError, ValueError) as e:
        raise _fail(path, f"invalid stored config ({e})") from None
    if config is not None and config != stored_config:
        diff = _first_difference(stored_config.to_dict(), config.to_dict())
        raise _fail(path, f"config mismatch: {diff or 'config type differs'}")
    model = build_model(stored_kind, stored_config)
    try:
        model.load_state_dict(ckpt["state_dict"], strict=True)
    except (RuntimeError, KeyError, TypeError) as e:
        raise _fail(path, f"weights do not fit the stored config ({e})") from None
    model.to(map_location).eval()
    calibration = None
    if ckpt.get("calibration") is not None:
        try:
            calibration = HighThreshold.from_dict(ckpt["calibration"])
        except (TypeError, ValueError) as e:
            raise _fail(path, f"invalid stored calibration ({e})") from None
    model.calibration = calibration
    meta = CheckpointMeta(
        path=str(path),
        kind=stored_kind,
        config=stored_config,
        step=int(ckpt["step"]),
        epoch=int(ckpt["epoch"]),
        optimizer_state=ckpt.get("optimizer"),
        data_summary=dict(ckpt.get("data_summary") or {}),
        metrics=dict(ckpt.get("metrics") or {}),
        extra=dict(ckpt.get("extra") or {}),
        torch_version=str(ckpt.get("torch_version", "")),
        calibration=calibration,
    )
    return model, meta
