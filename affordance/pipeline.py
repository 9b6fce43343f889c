"""End to end in one command: collect random retrievals, train the retrieval module, and
draw its affordance map over a fresh pile.

    python -m affordance.pipeline --scene washer --small [--out DIR]

``--small`` is a few minutes on a laptop CPU: 4 piles of 2 garments at a coarse 4 cm
resolution, 10 random retrievals each, 1024-point clouds, the tiny network for 5 epochs.
Without it the paper's sizes are used (2,000 piles x 10 retrievals = 20k samples, 4096-point
clouds, the paper's PointNet++ for 120 epochs): days on a CPU, see ``affordance.collect``
for running the collection on many workers or a Ray cluster.

Writes into DIR (default ``runs/pipeline-<scene>``)::

    data/retrieval/   the collected samples (affordance.data format)
    train/            last.pt, best.pt, metrics.csv, curve.png (affordance.train)
    heatmap.png       predicted A_retrieve over the observed cloud of a pile not trained on
    heatmap.npz       that cloud (points), its scores and the pile seed

Rerunning continues: the collection skips the piles on disk and training resumes from
``train/last.pt`` up to the epochs asked for.
"""

from __future__ import annotations

import dataclasses
import io
import os
import pathlib
import sys
from collections.abc import Sequence

import numpy as np

from scenes.config import DEFAULT_ARCH, OBSERVATION_POINTS
from taichi_garment.atomic import atomic_write

from .collect import CollectConfig, CollectError, collect, pile_seed
from .data import DataError
from .modules import PAPER_HIGH_THRESHOLD
from .progress import format_auroc

__all__ = ["PipelineConfig", "PipelineResult", "SMALL", "PAPER", "check_pipeline_out", "run",
           "save_heatmap", "main"]


@dataclasses.dataclass(frozen=True)
class PipelineConfig:
    """Sizes of an end-to-end run (``garments`` / ``resolution`` None: the scene's own)."""

    piles: int
    retrievals_per_pile: int
    garments: int | None
    resolution: float | None
    num_points: int
    epochs: int
    batch_size: int
    model_size: str  # affordance.train.ModelSize value

    def __post_init__(self) -> None:
        if min(self.piles, self.retrievals_per_pile, self.epochs, self.batch_size) < 1:
            raise ValueError("piles, retrievals per pile, epochs and batch size must be >= 1")
        if self.piles < 2:
            # The split is by pile: one pile is held out, at least one is trained on.
            raise ValueError(f"need >= 2 piles (one is held out), got {self.piles}")


SMALL = PipelineConfig(piles=4, retrievals_per_pile=10, garments=2, resolution=0.04,
                       num_points=1024, epochs=5, batch_size=8, model_size="tiny")
PAPER = PipelineConfig(piles=2000, retrievals_per_pile=10, garments=None, resolution=None,
                       num_points=OBSERVATION_POINTS, epochs=120, batch_size=128,
                       model_size="paper")


@dataclasses.dataclass
class PipelineResult:
    data: pathlib.Path
    checkpoint: pathlib.Path
    heatmap: pathlib.Path
    heatmap_data: pathlib.Path
    samples: int
    success_ratio: float
    val_auroc: float


def save_heatmap(path: pathlib.Path, points: np.ndarray, scores: np.ndarray, title: str,
                 view: tuple[float, float] = (30.0, -60.0)) -> None:
    """3-D scatter of ``points`` (N, 3) m coloured by ``scores`` (N,), seen from ``view``
    (elevation, azimuth in degrees). The colour scale is fixed to [0, 1], so maps of
    different models and piles compare; ``title`` should give the scores' actual range
    (a barely trained model's 0.5686-0.5720 is one colour, not the full colour bar)."""
    fig = heatmap_figure(points, scores, title, view)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    atomic_write(path, lambda f: f.write(buf.getvalue()))


def heatmap_figure(points: np.ndarray, scores: np.ndarray, title: str,
                   view: tuple[float, float] = (30.0, -60.0)):
    """The figure of :func:`save_heatmap` (scores on the fixed [0, 1] colour scale). The
    object API, not pyplot: no global backend switch in the host process."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(7, 6))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(projection="3d")
    sc = ax.scatter(points[:, 0], points[:, 1], points[:, 2], c=scores, cmap="viridis",
                    vmin=0.0, vmax=1.0, s=4, depthshade=False)
    ax.view_init(elev=view[0], azim=view[1])
    ax.set(xlabel="x (m)", ylabel="y (m)", zlabel="z (m)", title=title)
    # Equal axis scales: the pile's shape, not a stretched one.
    span = np.ptp(points, axis=0).max() / 2 or 0.1
    for c, setter in zip(points.min(0) / 2 + points.max(0) / 2,
                         (ax.set_xlim, ax.set_ylim, ax.set_zlim)):
        setter(c - span, c + span)
    fig.colorbar(sc, ax=ax, shrink=0.7, label="predicted retrieval affordance")
    return fig


def _fresh_pile(scene: str, sizes: PipelineConfig, seed: int, arch: str = DEFAULT_ARCH):
    """The observation of the first pile after the collected ones that settles."""
    from scenes.env import GarmentPileEnv
    from scenes.pile import PileError

    env = GarmentPileEnv(scene, garments=sizes.garments, resolution=sizes.resolution,
                         arch=arch, num_points=sizes.num_points)
    last = None
    for index in range(sizes.piles, sizes.piles + 10):
        s = pile_seed(seed, index)  # index >= piles: never in the training data
        try:
            return s, env.reset(seed=s)
        except PileError as e:
            last = e
    raise CollectError(f"no {scene} pile settled for the heat map: {last}")


def check_pipeline_out(out: pathlib.Path) -> None:
    """Refuse (one :class:`CollectError` line) an output folder that is a file, cannot be
    written, or holds files that are not an earlier pipeline run's (``data/`` or
    ``train/``): a rerun continues an earlier run, it must not mix into other files."""
    from taichi_garment.validation import CliError, check_output_dir

    try:
        check_output_dir(out, marker="heatmap.npz")
    except CliError as e:
        if not (out.is_dir() and ((out / "data").is_dir() or (out / "train").is_dir())):
            raise CollectError(str(e)) from None
    if out.is_dir() and not os.access(out, os.W_OK | os.X_OK):
        raise CollectError(f"--out {out}: no permission to write there")


def run(scene: str, out: os.PathLike | str, sizes: PipelineConfig, *, seed: int = 0,
        workers: int | None = None, progress: bool = True,
        arch: str = DEFAULT_ARCH) -> PipelineResult:
    import torch

    import taichi_garment as tg
    from scenes.config import get_scene

    from .train import ModelSize, TrainConfig, train

    out = pathlib.Path(out)
    data = out / "data"
    say = print  # stage lines always; ``progress`` is about the bars
    say(f"[1/3] collecting {sizes.piles} {scene} piles x {sizes.retrievals_per_pile} random "
        f"retrievals into {data}")
    cfg = CollectConfig(scene=scene, out=str(data), piles=sizes.piles,
                        retrievals_per_pile=sizes.retrievals_per_pile, workers=workers,
                        seed=seed, garments=sizes.garments, resolution=sizes.resolution,
                        num_points=sizes.num_points, arch=arch, progress=progress)
    stats = collect(cfg)
    say("      " + stats.summary())

    train_dir = out / "train"
    say(f"[2/3] training the retrieval module ({sizes.model_size} network, {sizes.epochs} "
        f"epochs) into {train_dir}")
    tcfg = TrainConfig(module="retrieval", data=str(data / "retrieval"), out=str(train_dir),
                       epochs=sizes.epochs, batch_size=sizes.batch_size, seed=seed,
                       model_size=ModelSize(sizes.model_size), val_fraction=0.25,
                       resume=(train_dir / "last.pt").is_file(), progress=progress)
    result = train(tcfg)
    last = result.history[-1] if result.history else {}
    from .dataset import ShardDataset

    labels = ShardDataset(data / "retrieval", "retrieval", split="all").arrays["label"]

    say("[3/3] predicting the affordance map of a fresh pile")
    tg.ensure_init(arch)
    s, obs = _fresh_pile(scene, sizes, seed, arch)
    model = result.model.eval()
    with torch.inference_mode():
        scores = model(torch.from_numpy(np.asarray(obs.points, np.float32))[None])[0].numpy()
    heatmap, npz = out / "heatmap.png", out / "heatmap.npz"
    p_high = float((scores > PAPER_HIGH_THRESHOLD).mean())
    cam = get_scene(scene).camera
    # As the scene camera sees it: matplotlib's azimuth is where the eye is, opposite to
    # the camera's viewing yaw.
    save_heatmap(heatmap, obs.points, scores,
                 f"{scene} pile {s}: A_retrieve in [{scores.min():.4f}, {scores.max():.4f}],"
                 f" P_high {p_high:.2f}", view=(cam.pitch_deg, cam.yaw_deg + 180.0))
    atomic_write(npz, lambda f: np.savez(f, points=obs.points, scores=scores,
                                         pile_seed=np.int64(s)))
    return PipelineResult(data=data / "retrieval", checkpoint=result.last_checkpoint,
                          heatmap=heatmap, heatmap_data=npz, samples=len(labels),
                          success_ratio=float(labels.mean()) if len(labels) else float("nan"),
                          val_auroc=float(last.get("val_auroc", float("nan"))))


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import (
        CommandParser,
        add_arch_argument,
        add_out_argument,
        add_scene_argument,
        add_seed_argument,
        parse_command_line,
    )
    from taichi_garment.validation import int_range

    from .checkpoint import CheckpointError
    from .train import TrainError

    p = CommandParser(
        prog="python -m affordance.pipeline",
        description="Collect random retrievals, train the retrieval affordance, and draw its "
                    "map over a fresh pile (--small: minutes on a CPU).")
    add_scene_argument(p)
    p.add_argument("--small", action="store_true",
                   help="tiny run: 4 piles x 10 retrievals, 2 garments, tiny network, 5 epochs")
    add_out_argument(p, help="output folder (default runs/pipeline-<scene>)")
    add_seed_argument(p, help="run seed >= 0 (default %(default)s)")
    p.add_argument("--workers", type=int_range(0), default=0,
                   help="collection workers (default 0: every core)")
    p.add_argument("--piles", type=int_range(2), help="override the number of piles")
    p.add_argument("--epochs", type=int_range(1), help="override the training epochs")
    add_arch_argument(p)
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    a, status = parse_command_line(p, argv)
    if a is None:
        return status
    out = pathlib.Path(a.out or f"runs/pipeline-{a.scene}")
    try:
        from scenes.config import get_scene

        get_scene(a.scene)  # fail before anything is written
        check_pipeline_out(out)
        sizes = SMALL if a.small else PAPER
        sizes = dataclasses.replace(sizes, **{k: v for k, v in
                                              (("piles", a.piles), ("epochs", a.epochs))
                                              if v is not None})
        r = run(a.scene, out, sizes, seed=a.seed, workers=a.workers or None,
                progress=not a.no_progress, arch=a.arch)
    except (CollectError, DataError, CheckpointError, TrainError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(f"done: {r.samples} retrieval samples (success ratio {r.success_ratio:.1%}), "
          f"held-out AUROC {format_auroc(r.val_auroc)}")
    print(f"  data:       {r.data}")
    print(f"  checkpoint: {r.checkpoint}")
    print(f"  heat map:   {r.heatmap} (scores in {r.heatmap_data})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
