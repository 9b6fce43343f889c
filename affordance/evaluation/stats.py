"""Statistics of episodes: success rates with Wilson intervals, and decision times."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .episodes import EpisodeEnd, adaptation_ended_episode

__all__ = ["Z95", "wilson_interval", "summarise", "timing"]

Z95 = 1.959963984540054  # the standard normal's 0.975 quantile


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval of a binomial proportion (scipy's ``binomtest(...)
    .proportion_ci(method="wilson")`` at the confidence of ``z``); (0, 1) when ``n`` is 0.
    Unlike the normal approximation it stays inside [0, 1] and is not degenerate at 0/n
    and n/n."""
    from scipy import stats

    if n < 0 or not 0 <= successes <= n:
        raise ValueError(f"need 0 <= successes <= n, got {successes}/{n}")
    if n == 0:
        return (0.0, 1.0)
    confidence = 0.95 if z == Z95 else float(1.0 - 2.0 * stats.norm.sf(z))
    ci = stats.binomtest(int(successes), int(n)).proportion_ci(
        confidence_level=confidence, method="wilson")
    return (max(0.0, float(ci.low)), min(1.0, float(ci.high)))


def summarise(episodes: Sequence[Mapping[str, Any]]) -> dict[str, Any]:
    """Success rate (with its Wilson interval) and the other metrics over episodes.

    Attempts are retrievals and the adaptations that ended their episode, judged failed
    or diverged (a diverged retrieval is a failed attempt too): the success rate is
    successful retrievals over attempts."""
    retrievals = [s for e in episodes for s in e["steps"] if s["kind"] == "retrieve"]
    adaptations = [s for e in episodes for s in e["steps"] if s["kind"] == "pick_place"]
    failed_adaptations = [s for s in adaptations if adaptation_ended_episode(s)]
    attempts = retrievals + failed_adaptations
    n, k = len(attempts), sum(s["success"] for s in retrievals)
    lo, hi = wilson_interval(k, n)
    per_episode = [e["retrieved"] for e in episodes]
    rounds = Counter(str(s["rounds"]) for s in retrievals)
    return {
        "num_episodes": len(episodes),
        "attempts": n,
        "retrievals": len(retrievals),
        "failed_adaptations": len(failed_adaptations),
        "successes": k,
        "success_rate": (k / n) if n else None,
        "ci95": [round(lo, 6), round(hi, 6)],
        "garments_per_episode": float(np.mean(per_episode)) if per_episode else 0.0,
        "cleared": sum(e["end"] == EpisodeEnd.CLEARED.value for e in episodes),
        "ends": dict(sorted(Counter(e["end"] for e in episodes).items())),
        "failure_reasons": dict(sorted(Counter(s["reason"] for s in attempts
                                               if not s["success"]).items())),
        "adaptations": len(adaptations),
        "adaptations_per_retrieval": (len(adaptations) / len(retrievals)) if retrievals
        else None,
        "adaptation_failures": dict(sorted(Counter(s["reason"] for s in adaptations
                                                   if not s["success"]).items())),
        "rounds_before_retrieval": dict(sorted(rounds.items())),
    }


def timing(times: Sequence[float]) -> dict[str, float | int]:
    t = np.asarray(times, dtype=np.float64)
    return {"steps": int(t.size),
            "decision_s_mean": float(t.mean()) if t.size else 0.0,
            "decision_s_median": float(np.median(t)) if t.size else 0.0,
            "decision_s_max": float(t.max()) if t.size else 0.0}
