"""Where an evaluation finds its learned modules, and the policies built from them."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Callable, Mapping, Sequence

import numpy as np

from ..modules import PAPER_HIGH_THRESHOLD, AffordanceModel, ModuleKind
from ..policy import Policy, Stage, make_policy, policy_spec, required_modules
from .config import EvalConfig, EvalError

__all__ = ["BUNDLED_CHECKPOINTS", "PolicyFactory", "checkpoint_candidates", "find_checkpoints",
           "checkpoint_factory"]

# The trained modules committed with the code (README "Results" says how they were made):
# an evaluation without --checkpoints uses them, so nobody has to train to evaluate.
BUNDLED_CHECKPOINTS = pathlib.Path(__file__).resolve().parents[2] / "checkpoints"


def checkpoint_candidates(root: os.PathLike | str, scene: str, stage: Stage,
                          kind: ModuleKind) -> list[pathlib.Path]:
    base = pathlib.Path(root) / scene / stage.value
    return [base / f"{kind.value}.pt", base / kind.value / "best.pt",
            base / kind.value / "last.pt"]


def find_checkpoints(root: os.PathLike | str | None, scenes: Sequence[str],
                     policies: Sequence[str], stage_override: Stage | None = None,
                     ) -> dict[tuple[str, Stage, ModuleKind], pathlib.Path]:
    """The checkpoint file of every (scene, stage, module) the policies need; one
    :class:`EvalError` line naming everything missing. ``root`` None: the bundled
    checkpoints. ``stage_override``: every learned policy uses that stage's modules."""
    need = required_modules(policies, stage_override)
    if not need:
        return {}
    users = {stage: sorted(p for p in policies if policy_spec(p).modules and
                           (stage_override or policy_spec(p).stage) is stage) for stage in need}
    bundled = root is None
    if bundled:
        root = BUNDLED_CHECKPOINTS
    found, missing = {}, []
    for scene in scenes:
        for stage, kinds in need.items():
            for kind in sorted(kinds, key=lambda k: k.value):
                cands = checkpoint_candidates(root, scene, stage, kind)
                hit = next((c for c in cands if c.is_file()), None)
                if hit is None:
                    missing.append(f"{cands[0]} (or {kind.value}/best.pt, last.pt)")
                else:
                    found[(scene, stage, kind)] = hit
    if missing:
        names = sorted({p for ps in users.values() for p in ps})
        hint = " (the bundled checkpoints; pass --checkpoints DIR for others)" if bundled else ""
        raise EvalError(f"missing checkpoints for {', '.join(names)}{hint}: "
                        f"{'; '.join(missing)}")
    return found


def _load_models(paths: Mapping[tuple[str, Stage, ModuleKind], pathlib.Path]
                 ) -> dict[tuple[str, Stage, ModuleKind], AffordanceModel]:
    from ..checkpoint import CheckpointError, load_checkpoint

    models = {}
    for key, path in paths.items():
        try:
            models[key], _ = load_checkpoint(path, kind=key[2])
        except CheckpointError as e:
            raise EvalError(str(e)) from None
    return models


PolicyFactory = Callable[[str, str, np.random.Generator], Policy]


def checkpoint_factory(config: EvalConfig,
                       paths: Mapping[tuple[str, Stage, ModuleKind], pathlib.Path] | None = None
                       ) -> PolicyFactory:
    """Build policies from ``config.checkpoints`` (models loaded once, shared by policies);
    ``paths``: what :func:`find_checkpoints` found for ``config``, if the caller has it."""
    if paths is None:
        paths = find_checkpoints(config.checkpoints, config.scenes, config.policies,
                                 config.stage)
    models = _load_models(paths)

    def factory(scene: str, name: str, rng: np.random.Generator) -> Policy:
        spec = policy_spec(name)
        stage = config.stage or spec.stage
        kw = {k.value: models[(scene, stage, k)] for k in spec.modules}
        threshold = PAPER_HIGH_THRESHOLD if config.paper_threshold else None
        return make_policy(name, rng=rng, scene=scene, p_high_threshold=threshold, **kw)

    return factory
