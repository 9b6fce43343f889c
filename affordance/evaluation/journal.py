"""The finished episodes of an evaluation, kept so that none is run twice.

An evaluation of 60 piles x 10 policies per scene runs for hours on a CPU; an interruption
must not cost the piles already done. Each finished pile (every policy's episode on it, or
why it could not be built) is written here as one file, atomically, the moment it
finishes. A rerun reads them and runs only what is missing: the rest of the piles after an
interruption, the new piles of a rerun with more ``--episodes`` (a pile's result does not
depend on how many follow it), and only the new policies' episodes of a rerun with more
``--policy`` names (the others' episodes on those piles are kept). The journal belongs
to the settings that decide a pile (:func:`run_fingerprint`; a journal of other settings
is started afresh), and each episode to its policy's own fingerprint
(:func:`policy_fingerprints`: its name, the stage and threshold rule, and the bytes of
its checkpoints), so an episode of a retrained module is run again.
:func:`affordance.evaluate.main` keeps the journal beside ``--out`` as ``.<name>.piles/``.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import pathlib
import pickle
import shutil
from collections.abc import Mapping
from typing import Any

from taichi_garment.atomic import atomic_write, atomic_write_text

from .config import EvalConfig

__all__ = ["PileEpisodes", "EpisodeJournal", "journal_path", "run_fingerprint",
           "policy_fingerprints"]

_META = "journal.json"
_VERSION = 1
# Settings that do not change what a pile's episodes are (the policies' own settings are in
# their fingerprints): a rerun may differ in them.
_NOT_FINGERPRINTED = ("out", "workers", "episodes", "policies", "checkpoints", "stage",
                      "paper_threshold", "figures", "journal_only")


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
        policies: policy name -> the fingerprint of the policy that ran the episode.
        capture: the figure policy's observations (before, after its first adaptation),
            or None.
        capture_policy: the policy fingerprint ``capture`` belongs to.
    """

    scene: str
    index: int
    pile_seed: int
    skipped: str | None = None
    episodes: dict[str, dict[str, Any]] = dataclasses.field(default_factory=dict)
    times: dict[str, list[float]] = dataclasses.field(default_factory=dict)
    policies: dict[str, str] = dataclasses.field(default_factory=dict)
    capture: tuple[Any, Any] | None = None
    capture_policy: str | None = None

    def keep(self, fingerprints: Mapping[str, str]) -> PileEpisodes:
        """This pile with only the episodes of policies whose fingerprint is still
        ``fingerprints[name]``."""
        names = [n for n, f in self.policies.items() if fingerprints.get(n) == f]
        capture = self.capture if self.capture_policy in fingerprints.values() else None
        return dataclasses.replace(
            self, episodes={n: self.episodes[n] for n in names},
            times={n: self.times[n] for n in names},
            policies={n: self.policies[n] for n in names}, capture=capture,
            capture_policy=self.capture_policy if capture is not None else None)

    def merged(self, other: PileEpisodes) -> PileEpisodes:
        """This pile with ``other``'s episodes (of the same pile) added."""
        capture = other.capture if other.capture is not None else self.capture
        return dataclasses.replace(
            self, episodes={**self.episodes, **other.episodes},
            times={**self.times, **other.times}, policies={**self.policies, **other.policies},
            capture=capture, capture_policy=(other.capture_policy if other.capture is not None
                                             else self.capture_policy))


def journal_path(out: os.PathLike | str) -> pathlib.Path:
    """Where the evaluation writing into ``out`` keeps its finished piles."""
    out = pathlib.Path(out)
    return out.with_name(f".{out.name}.piles")


def run_fingerprint(config: EvalConfig) -> str:
    """A digest of the settings that decide an evaluation's piles and episodes: the
    evaluation's, and each scene's (its physics and task: a journal of episodes run before
    the scene's grasp changed is another evaluation's)."""
    from scenes.config import get_scene

    settings = {k: v for k, v in config.to_dict().items() if k not in _NOT_FINGERPRINTED}
    settings["scene_configs"] = {s: repr(get_scene(s)) for s in config.scenes}
    return hashlib.sha256(json.dumps(settings, sort_keys=True, default=str).encode()).hexdigest()


def policy_fingerprints(config: EvalConfig,
                        checkpoints: Mapping[tuple[str, Any, Any], os.PathLike | str] | None,
                        scene: str) -> dict[str, str]:
    """Policy name -> a digest of what decides its episodes in ``scene`` beyond the piles:
    the name, the stage and threshold rule of a learned policy, and its checkpoints'
    bytes (``checkpoints``: as :func:`.checkpoints.find_checkpoints` returns them; None:
    the policies come from elsewhere, e.g. a test's factory, and the name stands alone)."""
    from ..policy import policy_spec

    out = {}
    for name in config.policies:
        spec = policy_spec(name)
        digest = hashlib.sha256(name.encode())
        if spec.modules and checkpoints is not None:
            stage = config.stage or spec.stage
            digest.update(f"{stage.value} {config.paper_threshold}".encode())
            for kind in sorted(spec.modules, key=lambda k: k.value):
                digest.update(pathlib.Path(checkpoints[(scene, stage, kind)]).read_bytes())
        out[name] = digest.hexdigest()
    return out


class EpisodeJournal:
    """The folder ``path`` of finished piles of the evaluation ``fingerprint``."""

    def __init__(self, path: os.PathLike | str, fingerprint: str) -> None:
        self.path = pathlib.Path(path)
        self.fingerprint = fingerprint

    def open(self) -> dict[tuple[str, int], PileEpisodes]:
        """The piles already finished, by (scene, index); a journal of another
        evaluation (or an unreadable one) is cleared and an empty one started."""
        found = self.read()
        if found is None:
            shutil.rmtree(self.path, ignore_errors=True)
            self.path.mkdir(parents=True, exist_ok=True)
            atomic_write_text(self.path / _META, json.dumps(
                {"version": _VERSION, "fingerprint": self.fingerprint}))
            found = {}
        return found

    def read(self) -> dict[tuple[str, int], PileEpisodes] | None:
        """The piles already finished, by (scene, index), changing nothing; None where
        ``path`` holds no journal of this evaluation."""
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
