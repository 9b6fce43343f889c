"""What a collection run is asked to do: :class:`CollectConfig` (checked on creation), the
:class:`Backend` it runs on and :class:`CollectError`, the one error for unusable input.

The run itself is :func:`affordance.collect.collect`; the CLI and the collection's layout on
disk are documented in :mod:`affordance.collect`.
"""

from __future__ import annotations

import dataclasses
import enum
import pathlib
from typing import Any

from scenes.config import (
    DEFAULT_ARCH,
    MIN_OBSERVATION_POINTS,
    OBSERVATION_POINTS,
    pile_settings_problem,
)

from .data import SampleKind

__all__ = ["Backend", "CollectConfig", "CollectError"]


class CollectError(ValueError):
    """Unusable collection input (unknown scene, bad sizes, a dataset of other settings)."""


class Backend(enum.Enum):
    LOCAL = "local"  # spawn-context processes on this machine (or this process, W = 1)
    RAY = "ray"  # Ray tasks, on a local instance or the cluster at --address


def _scene_names() -> tuple[str, ...]:
    from scenes.config import scene_names

    return scene_names()


@dataclasses.dataclass(frozen=True)
class CollectConfig:
    """One collection run. ``workers`` None: every core (local) or every Ray CPU (ray).
    ``max_piles`` stops after that many new piles (a bounded session; rerun to go on)."""

    scene: str
    out: str
    piles: int
    retrievals_per_pile: int = 10
    pick_place_per_pile: int = 0
    workers: int | None = 1
    backend: Backend = Backend.LOCAL
    address: str | None = None
    seed: int = 0
    garments: int | None = None
    resolution: float | None = None
    resolution_scale: float | None = None  # None: the scene's own
    categories: tuple[str, ...] | None = None
    num_points: int = OBSERVATION_POINTS
    arch: str = DEFAULT_ARCH
    threads_per_worker: int | None = None  # None: cores / workers
    max_piles: int | None = None
    chain: bool = True  # retrievals also from the smaller piles after a success
    place_checkpoint: str | None = None  # the pick pass: places from this place module
    progress: bool = True

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "backend", Backend(self.backend))
        names = _scene_names()
        if self.scene not in names:
            raise CollectError(f"unknown scene {self.scene!r}; valid scenes: {', '.join(names)}")
        if not self.out:
            raise CollectError("no output directory given")
        if self.piles < 1:
            raise CollectError(f"--piles must be >= 1, got {self.piles}")
        if self.retrievals_per_pile < 0 or self.pick_place_per_pile < 0:
            raise CollectError("actions per pile must be >= 0")
        if self.retrievals_per_pile + self.pick_place_per_pile == 0:
            raise CollectError("nothing to collect: give --retrievals-per-pile or "
                               "--pick-place-per-pile > 0")
        if self.workers is not None and self.workers < 1:
            raise CollectError(f"--workers must be >= 1, got {self.workers}")
        if self.address is not None and self.backend is not Backend.RAY:
            raise CollectError("--address is for --backend ray")
        if self.seed < 0:
            raise CollectError(f"--seed must be >= 0, got {self.seed}")
        problem = pile_settings_problem(garments=self.garments, resolution=self.resolution,
                                        resolution_scale=self.resolution_scale)
        if problem:
            raise CollectError(problem)
        if self.categories is not None:
            from taichi_garment.garments import GarmentCategory

            cats = tuple(str(c) for c in self.categories)
            try:
                set_(self, "categories", tuple(GarmentCategory.parse(c).value for c in cats))
            except ValueError:
                valid = ", ".join(c.value for c in GarmentCategory)
                raise CollectError(f"unknown category in {cats}; valid: {valid}") from None
        if self.num_points < MIN_OBSERVATION_POINTS:
            raise CollectError(f"--num-points must be >= {MIN_OBSERVATION_POINTS}, "
                               f"got {self.num_points}")
        if self.threads_per_worker is not None and self.threads_per_worker < 1:
            raise CollectError("--threads-per-worker must be >= 1")
        if self.max_piles is not None and self.max_piles < 1:
            raise CollectError(f"--max-piles must be >= 1, got {self.max_piles}")
        if self.place_checkpoint is not None:
            if self.retrievals_per_pile or not self.pick_place_per_pile:
                raise CollectError("the pick pass (--place-checkpoint) collects "
                                   "pick-and-places only: give --retrievals-per-pile 0 and "
                                   "--pick-place-per-pile > 0")
            if not pathlib.Path(self.place_checkpoint).is_file():
                raise CollectError(f"{self.place_checkpoint}: no such place checkpoint")

    @property
    def pick_pass(self) -> bool:
        return self.place_checkpoint is not None

    def dir_name(self, kind: SampleKind) -> str:
        """The subdirectory of ``out`` that holds ``kind`` samples."""
        if kind is SampleKind.ADAPTATION and self.pick_pass:
            return "pick"
        return kind.value

    @property
    def kinds(self) -> tuple[SampleKind, ...]:
        return tuple(k for k, n in ((SampleKind.RETRIEVAL, self.retrievals_per_pile),
                                    (SampleKind.ADAPTATION, self.pick_place_per_pile)) if n)

    def sample_settings(self) -> dict[str, Any]:
        """What determines the samples of a pile (a resumed run must match them)."""
        return {"seed": self.seed, "garments": self.garments, "resolution": self.resolution,
                "categories": list(self.categories) if self.categories else None,
                "num_points": self.num_points,
                "retrievals_per_pile": self.retrievals_per_pile,
                "pick_place_per_pile": self.pick_place_per_pile, "chain": self.chain,
                "place_checkpoint": _file_id(self.place_checkpoint),
                # Only when given, so that runs from before the flag still resume.
                **({"resolution_scale": self.resolution_scale}
                   if self.resolution_scale is not None else {})}


def _file_id(path: str | None) -> str | None:
    """A checkpoint's path and content hash: the pick pass's samples depend on its weights."""
    if path is None:
        return None
    import zlib

    return f"{path} crc32 {zlib.crc32(pathlib.Path(path).read_bytes()):08x}"
