"""The finished piles of an evaluation, kept so that no pile is run twice.

An evaluation of 60 piles x 10 policies per scene runs for hours on a CPU; an interruption
must not cost the piles already done. Each finished pile (every policy's episode on it, or
why it could not be built) is written here as one file, atomically, the moment it
finishes; a rerun of the same evaluation reads them and runs only the rest, and a rerun
with more ``--episodes`` only the new piles (a pile's result does not depend on how many
follow it). The journal belongs to one evaluation: its fingerprint (the settings that
decide the results, the number of episodes aside, and the bytes of the checkpoints) is
checked on opening, and a journal of other settings is started afresh.
:func:`affordance.evaluate.main` keeps it beside ``--out`` as ``.<name>.piles/``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import pickle
import shutil
from collections.abc import Iterable
from typing import Any

from taichi_garment.atomic import atomic_write, atomic_write_text

from .config import EvalConfig

__all__ = ["PileEpisodes", "EpisodeJournal", "journal_path", "run_fingerprint"]

_META = "journal.json"
_VERSION = 1
# Settings that change how a run goes, not what it finds: a rerun may differ in them.
_NOT_FINGERPRINTED = ("out", "workers", "episodes")


@dataclasses.dataclass
class PileEpisodes:
    """Every policy's episode on one evaluation pile.

    Attributes:
        scene: scene name.
        index: the pile's place in the run's seed block (pile seed = base + index).
        pile_seed: the pile's seed.
        skipped: why no acceptable pile came from this seed (None: it was built).
        episodes: policy name -> episode record (see :func:`.episodes.run_episode`).
        times: policy name -> decision times, s.
        capture: the figure policy's observations (before, after its first adaptation),
            or None.
    """

    scene: str
    index: int
    pile_seed: int
    skipped: str | None = None
    episodes: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    times: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    capture: tuple[Any, Any] | None = None


def journal_path(out: os.PathLike | str) -> pathlib.Path:
    """Where the evaluation writing into ``out`` keeps its finished piles."""
    out = pathlib.Path(out)
    return out.with_name(f".{out.name}.piles")


def run_fingerprint(config: EvalConfig, checkpoints: Iterable[os.PathLike | str] = ()) -> str:
    """A digest of what decides an evaluation's results: its settings and its modules."""
    settings = {k: v for k, v in config.to_dict().items() if k not in _NOT_FINGERPRINTED}
    digest = hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode())
    for path in sorted(str(p) for p in checkpoints):
        digest.update(pathlib.Path(path).read_bytes())
    return digest.hexdigest()


class EpisodeJournal:
    """The folder ``path`` of finished piles of the evaluation ``fingerprint``."""

    def __init__(self, path: os.PathLike | str, fingerprint: str) -> None:
        self.path = pathlib.Path(path)
        self.fingerprint = fingerprint

    def open(self) -> dict[tuple[str, int], PileEpisodes]:
        """The piles already finished, by (scene, index); a journal of another
        evaluation (or an unreadable one) is cleared and an empty one started."""
        found = self._read()
        if found is None:
            shutil.rmtree(self.path, ignore_errors=True)
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.path / _META, json.dumps(
                {"version": _VERSION, "fingerprint": self.fingerprint}))
            found = {}
        return found

    def _read(self) -> dict[tuple[str, int], PileEpisodes] | None:
        try:
            meta = json.loads((self.path / _META).read_text())
        except (OSError, ValueError):
            return None
        if meta != {"version": _VERSION, "fingerprint": self.fingerprint}:
            return None
        found = {}
        for f in sorted(self.path.glob("*.pkl")):
            try:
                pile = pickle.loads(f.read_bytes())  # our own files, written by add()
            except Exception:  # a file of a crashed writer: that pile runs again
                continue
            if isinstance(pile, PileEpisodes):
                found[(pile.scene, pile.index)] = pile
        return found

    def add(self, pile: PileEpisodes) -> None:
        data = pickle.dumps(pile, protocol=pickle.HIGHEST_PROTOCOL)
        atomic_write(self.path / f"{pile.scene}-{pile.index:04d}.pkl", lambda f: f.write(data))

    def remove(self) -> None:
        shutil.rmtree(self.path, ignore_errors=True)
