"""Online stage of the retrieval module: learn from the policy's own failures.

Each round runs the current retrieval affordance greedily (retrieve at its argmax) on fresh
piles in the simulator; every executed retrieval becomes a labelled sample and the failures
go into a hard-example buffer. Training batches then mix ``failures_per_batch`` samples from
the buffer with ``offline_per_batch`` offline samples (64 + 64 in the paper), so the model
keeps what the random-strategy data taught it while fixing where it is confidently wrong.
The offline samples come as whole clouds (a pile state's labels together, as the offline
epochs batch them), and a batch encodes each distinct cloud once.

The ``P_high`` threshold (:func:`~.modules.calibrate_high_threshold`) moves as the model
does: with a ``calibration_set`` (held-out piles) it is recalibrated after every round;
without one the checkpoint keeps the offline calibration, which then describes the model
before the online stage.
"""

from __future__ import annotations

import dataclasses
import pathlib
from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import Dataset

from .checkpoint import load_checkpoint, save_checkpoint
from .modules import PAPER_CALIBRATION_PRECISION, ModuleKind, calibrate_high_threshold

ONLINE_SEED_BASE = 2_000_000  # online piles never reuse offline (collect) or eval seeds


@dataclasses.dataclass(frozen=True)
class OnlineConfig:
    """Attributes:
    scene: scene name.
    rounds: collect-then-train rounds.
    episodes_per_round: policy episodes per round.
    steps_per_round: optimiser steps per round.
    failures_per_batch, offline_per_batch: batch composition.
    buffer_size: most recent failures kept.
    garments, resolution: pile size and garment edge length (m) of the online piles.
    resolution_scale: each category's default edge length times this (None: the scene's).
    seed: seeds the online piles and the batch sampling.
    """

    scene: str
    rounds: int = 5
    episodes_per_round: int = 4
    steps_per_round: int = 50
    failures_per_batch: int = 64
    offline_per_batch: int = 64
    buffer_size: int = 10_000
    garments: int | None = None
    resolution: float | None = None
    resolution_scale: float | None = None
    seed: int = 0

    def __post_init__(self):
        for name in ("rounds", "episodes_per_round", "steps_per_round", "buffer_size"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1")
        if self.failures_per_batch < 0 or self.offline_per_batch < 0:
            raise ValueError("batch composition must be >= 0")
        if self.failures_per_batch + self.offline_per_batch == 0:
            raise ValueError("a batch needs failures or offline samples")
        from scenes.config import pile_settings_problem

        problem = pile_settings_problem(resolution=self.resolution,
                                        resolution_scale=self.resolution_scale)
        if problem:
            raise ValueError(problem)


@dataclasses.dataclass
class OnlineResult:
    checkpoint: pathlib.Path
    history: list[dict]
    buffer_size: int


class HardBuffer:
    """Most recent failures: points (N,3) float32, supervised index, label 0."""

    def __init__(self, capacity: int):
        self.capacity = capacity
        self.items: list[tuple[np.ndarray, int, float]] = []

    def add(self, points: np.ndarray, index: int, label: float) -> None:
        self.items.append((np.asarray(points, np.float32), int(index), float(label)))
        del self.items[: max(0, len(self.items) - self.capacity)]

    def __len__(self) -> int:
        return len(self.items)

    def draw(self, k: int, rng: np.random.Generator) -> np.ndarray:
        """Positions in :attr:`items` of ``min(k, len(self))`` failures, without
        replacement: 64 draws from a buffer of 5 repeated each failure ~13 times a batch,
        and 100 such steps took the sofa's module from 0.775 to 0.603 (stop 34)."""
        return rng.choice(len(self.items), size=min(k, len(self.items)), replace=False)


def offline_draw(offline: Dataset, k: int, rng: np.random.Generator) -> list[int]:
    """About ``k`` offline samples for one batch: whole clouds in a random order until ``k``
    or more (a dataset with ``cloud_ids``, as the offline epochs batch it, so that the batch
    encodes a few clouds, not ``k``), else ``k`` samples drawn with replacement."""
    if k == 0 or len(offline) == 0:
        return []
    cloud_ids = getattr(offline, "cloud_ids", None)
    if cloud_ids is None:
        return [int(i) for i in rng.integers(len(offline), size=k)]
    picked: list[int] = []
    for c in rng.permutation(np.unique(cloud_ids)):
        picked.extend(np.flatnonzero(cloud_ids == c).tolist())
        if len(picked) >= k:
            break
    return picked


def batch_tensors(samples: list[tuple[object, np.ndarray, int, float]]
                  ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """``samples`` (key, points (N, 3), index, label), the key the same for samples of one
    cloud -> each distinct cloud once (U, N, 3), each sample's cloud (B,), index (B,) and
    label (B,): what :meth:`~.modules.AffordanceModel.logits` takes to encode a cloud once."""
    keys: dict[object, int] = {}
    distinct, clouds = [], []
    for key, points, *_ in samples:
        if key not in keys:
            keys[key] = len(distinct)
            distinct.append(np.asarray(points, np.float32))
        clouds.append(keys[key])
    return (torch.as_tensor(np.stack(distinct)), torch.as_tensor(clouds),
            torch.as_tensor([s[2] for s in samples]),
            torch.as_tensor([s[3] for s in samples], dtype=torch.float32))


def run_policy_episodes(model, env, pile_seeds, on_sample: Callable) -> list[dict]:
    """Greedy retrieval episodes; ``on_sample(points, index, label)`` for every retrieval.
    A seed that gives no acceptable pile is recorded as skipped (``"skipped"``: why), as
    the evaluation and the collector do, not raised."""
    from scenes.pile import PileError

    stats = []
    model.eval()
    for seed in pile_seeds:
        try:
            obs = env.reset(seed=int(seed))
        except PileError as e:
            stats.append({"pile_seed": int(seed), "skipped": str(e)})
            continue
        retrieved = 0
        while not env.done:
            with torch.no_grad():
                scores = model(torch.as_tensor(obs.points)[None])[0].numpy()
            index = int(np.argmax(scores))
            outcome = env.retrieve(obs.points[index])
            on_sample(obs.points, index, float(outcome.success))
            retrieved += int(outcome.success)
            if not env.done:
                obs = env.observe()
        stats.append({"pile_seed": int(seed), "retrieved": retrieved})
    return stats


def online_train(
    model_path: str | pathlib.Path,
    offline: Dataset,
    cfg: OnlineConfig,
    out: str | pathlib.Path,
    *,
    lr: float = 8e-4,
    weight_decay: float = 1e-4,
    env=None,
    progress: Callable[[str], None] | None = None,
    calibration_set: Dataset | None = None,
    calibration_precision: float = PAPER_CALIBRATION_PRECISION,
) -> OnlineResult:
    """Fine-tune the retrieval checkpoint at ``model_path`` online; write ``out/online.pt``.

    ``offline`` yields dicts with ``points``, ``index``, ``label`` (a ShardDataset);
    ``calibration_set`` (held-out retrievals, same items) recalibrates ``P_high``'s
    threshold after each round.
    """
    from scenes.env import GarmentPileEnv

    model, meta = load_checkpoint(model_path, kind=ModuleKind.RETRIEVAL)
    opt = torch.optim.Adam(model.parameters(), lr=lr, weight_decay=weight_decay)
    env = env or GarmentPileEnv(cfg.scene, garments=cfg.garments, resolution=cfg.resolution,
                                resolution_scale=cfg.resolution_scale)
    rng = np.random.default_rng(cfg.seed)
    buffer = HardBuffer(cfg.buffer_size)
    history: list[dict] = []
    out = pathlib.Path(out)
    path = out / "online.pt"
    step = meta.step
    seeds = ONLINE_SEED_BASE + cfg.seed * 100_000 + np.arange(cfg.rounds * cfg.episodes_per_round)
    executed: list[float] = []

    def on_sample(points, index, label):
        executed.append(label)
        if label == 0.0:
            buffer.add(points, index, label)

    offline_clouds = getattr(offline, "cloud_ids", None)
    for r in range(cfg.rounds):
        executed.clear()
        round_seeds = seeds[r * cfg.episodes_per_round : (r + 1) * cfg.episodes_per_round]
        episodes = run_policy_episodes(model, env, round_seeds, on_sample)
        built = [e for e in episodes if "skipped" not in e]
        model.train()
        losses = []
        for _ in range(cfg.steps_per_round):
            # Each distinct cloud is encoded once (a failure drawn twice, the samples of one
            # offline pile state): without that a step encoded 128 clouds, and a round of 50
            # steps took most of the online stage's time on a CPU.
            samples = []
            if len(buffer):
                for i in buffer.draw(cfg.failures_per_batch, rng):
                    points, index, label = buffer.items[int(i)]
                    samples.append((("failure", int(i)), points, index, label))
            for i in offline_draw(offline, cfg.offline_per_batch, rng):
                s = offline[i]
                key = ("offline", int(offline_clouds[i]) if offline_clouds is not None else i)
                samples.append((key, np.asarray(s["points"]), int(s["index"]),
                                float(s["label"])))
            if not samples:
                break
            points, clouds, index, label = batch_tensors(samples)
            logit = model.logits(points, None, clouds).gather(1, index.view(-1, 1)).squeeze(1)
            loss = F.binary_cross_entropy_with_logits(logit, label)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            step += 1
            losses.append(loss.item())
        if calibration_set is not None and len(calibration_set):
            from .train import held_out_scores

            scores, labels, _ = held_out_scores(model, calibration_set, 64,
                                                torch.device("cpu"))
            model.calibration = calibrate_high_threshold(scores, labels,
                                                         precision=calibration_precision)
        row = {
            "round": r + 1, "step": step, "retrievals": len(executed),
            "success_rate": float(np.mean(executed)) if executed else float("nan"),
            "retrieved_per_episode": float(np.mean([e["retrieved"] for e in built]))
            if built else float("nan"),
            "skipped_piles": len(episodes) - len(built),
            "buffer": len(buffer), "loss": float(np.mean(losses)) if losses else float("nan"),
            "high_threshold": None if model.calibration is None else model.calibration.threshold,
        }  # fmt: skip
        history.append(row)
        save_checkpoint(
            path,
            model,
            model.config,
            step=step,
            epoch=meta.epoch,
            optimizer_state=opt.state_dict(),
            data_summary={"online": dataclasses.asdict(cfg)},
            metrics=row,
            extra={"online_history": history},
        )
        if progress:
            progress(
                f"online round {r + 1}/{cfg.rounds}: success {row['success_rate']:.2f}, "
                f"buffer {len(buffer)}, loss {row['loss']:.4f}"
            )
    return OnlineResult(path, history, len(buffer))
