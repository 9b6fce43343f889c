"""One episode: a policy acts until the environment's episode ends (the record it leaves)."""

from __future__ import annotations

import dataclasses
import enum
import time
import zlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from ..policy import Action, ActionKind, AffordancePolicy, Policy

__all__ = ["EpisodeEnd", "run_episode", "failed_adaptation", "adaptation_ended_episode",
           "policy_rng"]


def policy_rng(seed: int, scene: str, episode: int) -> np.random.Generator:
    # Seeded by (run seed, scene, episode) only: every policy gets the same stream.
    return np.random.default_rng(np.random.SeedSequence([seed, zlib.crc32(scene.encode()),
                                                         episode]))


def _round(x: Sequence[float] | None, nd: int = 6) -> list[float] | None:
    return None if x is None else [round(float(v), nd) for v in x]


def _step_record(action: Action, outcome) -> dict[str, Any]:
    rec = action.to_dict()
    for k in ("point", "pick", "place"):
        if k in rec:
            rec[k] = _round(rec[k])
    if rec["p_high"] is not None:
        rec["p_high"] = round(rec["p_high"], 6)
    rec.update(
        success=bool(outcome.success),
        reason=outcome.reason.value,
        target=outcome.target,
        held=list(getattr(outcome, "held", ())),
        moved_out=list(outcome.moved_out),
        sim_time=round(float(outcome.sim_time), 6),
    )
    return rec


class EpisodeEnd(enum.Enum):
    CLEARED = "cleared"  # every garment retrieved
    RETRIEVAL_FAILED = "retrieval_failed"
    ADAPTATION_FAILED = "adaptation_failed"  # a pick-and-place the judge failed
    STEP_BUDGET = "step_budget"
    DIVERGED = "diverged"
    # Garments are left but the camera sees none of them (an adaptation moved them out of
    # view): no policy can act on an empty cloud.
    NOTHING_VISIBLE = "nothing_visible"


@dataclasses.dataclass
class Capture:
    """Observations around the first adaptation of a figure episode (for heat maps)."""

    policy: AffordancePolicy
    before: Any = None
    after: Any = None


def run_episode(env, policy: Policy, capture: Capture | None = None
                ) -> tuple[dict[str, Any], list[float]]:
    """Run ``policy`` until the environment's episode ends; the deterministic record and
    the decision times (s) per step."""
    obs = env.observe()
    steps, times = [], []
    if capture is not None:
        capture.before = obs
    blind = False
    while not env.done:
        if len(obs.points) == 0:
            blind = True
            break
        t0 = time.perf_counter()
        action = policy.act(obs)
        times.append(time.perf_counter() - t0)
        if action.kind is ActionKind.RETRIEVE:
            outcome = env.retrieve(np.asarray(action.point))
        else:
            outcome = env.pick_place(np.asarray(action.pick), np.asarray(action.place))
        steps.append(_step_record(action, outcome))
        if env.done and not getattr(env, "garments_left_ids", (1,)):
            break  # nothing left to observe
        obs = env.observe()
        if capture is not None and capture.after is None:
            if action.kind is ActionKind.PICK_PLACE:
                capture.after = obs
            else:
                capture.before = obs  # no adaptation yet: keep the latest pre-decision view
    retrieved = sum(1 for s in steps if s["kind"] == "retrieve" and s["success"])
    last = steps[-1] if steps else None
    if last is not None and last["reason"] == "diverged":
        end = EpisodeEnd.DIVERGED
    elif blind:
        end = EpisodeEnd.NOTHING_VISIBLE
    elif len(getattr(env, "garments_left_ids", (1,))) == 0:
        end = EpisodeEnd.CLEARED
    elif last is not None and last["kind"] == "retrieve" and not last["success"]:
        end = EpisodeEnd.RETRIEVAL_FAILED
    elif last is not None and failed_adaptation(last):
        end = EpisodeEnd.ADAPTATION_FAILED
    else:
        end = EpisodeEnd.STEP_BUDGET
    return {"steps": steps, "retrieved": retrieved, "end": end.value}, times


def failed_adaptation(step: Mapping[str, Any]) -> bool:
    from scenes.judge import OutcomeReason

    return step["kind"] == "pick_place" and OutcomeReason(step["reason"]).failed_adaptation


def adaptation_ended_episode(step: Mapping[str, Any]) -> bool:
    """A pick-and-place that ended its episode: judged failed, or the simulation diverged
    during it. Either is a failed attempt of the policy's (a diverged retrieval is one too);
    counting only the judged ones left an adaptation policy's divergences out of its
    success rate (5 of the sofa's 113 `full` attempts, stop 35)."""
    from scenes.judge import OutcomeReason

    return failed_adaptation(step) or (step["kind"] == "pick_place"
                                       and step["reason"] == OutcomeReason.DIVERGED.value)
