"""An evaluation's report: ``results.json``, ``results.md`` and the console table."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
from collections.abc import Mapping
from typing import Any

from taichi_garment.atomic import atomic_write_text

from ..policy import AffordancePolicy
from .config import SEEDS_PER_RUN, EvalConfig

__all__ = ["FORMAT", "FORMAT_VERSION", "EvalReport", "format_table", "write_report"]

FORMAT = "taichi-garment-eval"
FORMAT_VERSION = 1


@dataclasses.dataclass
class EvalReport:
    config: EvalConfig
    results: dict[str, dict[str, dict[str, Any]]]  # scene -> policy -> summary + episodes
    timing: dict[str, dict[str, dict[str, Any]]]  # scene -> policy -> decision times
    heatmaps: dict[str, tuple[AffordancePolicy, Any, Any]]  # scene -> (policy, before, after)
    wall_time: float
    # scene -> piles whose seed gave no acceptable pile (replaced by the next seed)
    skipped: dict[str, list[dict[str, Any]]] = dataclasses.field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {
            "format": FORMAT,
            "format_version": FORMAT_VERSION,
            "config": self.config.to_dict(),
            "seeds": {
                "scheme": f"pile seed = {self.config.split.seed_base} + seed*{SEEDS_PER_RUN} "
                          f"+ episode; training piles use 63-bit hashed seeds",
                "pile_seeds": {scene: sorted({e["pile_seed"] for r in res.values()
                                              for e in r["episodes"]})
                               for scene, res in self.results.items()},
                "skipped": self.skipped,
            },
            "results": self.results,
            "timing": {"wall_s": round(self.wall_time, 3), "per_policy": self.timing},
        }



def _rate(s: Mapping[str, Any]) -> str:
    if s["success_rate"] is None:
        return "n/a"
    lo, hi = s["ci95"]
    return f"{s['success_rate']:.3f} [{lo:.3f}, {hi:.3f}]"


_COLUMNS = ("scene", "policy", "success [95% CI]", "succ/att", "garments/ep", "cleared",
            "adapt/retr", "decision s", "failures (retrieval and adaptation)")


def _rows(report: EvalReport) -> list[list[str]]:
    rows = []
    for scene, per in report.results.items():
        for name, s in per.items():
            t = report.timing[scene][name]
            fails = ", ".join(f"{k} {v}" for k, v in s["failure_reasons"].items()) or "-"
            apr = s["adaptations_per_retrieval"]
            rows.append([scene, name, _rate(s), f"{s['successes']}/{s['attempts']}",
                         f"{s['garments_per_episode']:.2f}", f"{s['cleared']}/{s['num_episodes']}",
                         "n/a" if apr is None else f"{apr:.2f}",
                         f"{t['decision_s_mean']:.3f}", fails])
    return rows


def format_table(report: EvalReport) -> str:
    rows = [list(_COLUMNS)] + _rows(report)
    widths = [max(len(r[c]) for r in rows) for c in range(len(_COLUMNS))]
    lines = ["  ".join(v.ljust(w) for v, w in zip(r, widths)).rstrip() for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def _base(seed_base: int) -> str:
    """``10**6`` or ``2*10**6``: the block's base as the scheme writes it (no seed number
    in results.md is a pile that was replaced)."""
    k, rest = divmod(seed_base, 10**6)
    return str(seed_base) if rest else ("10**6" if k == 1 else f"{k}*10**6")


def _markdown(report: EvalReport) -> str:
    c = report.config
    head = [
        "# Retrieval evaluation",
        "",
        f"Split `{c.split.value}`, {c.episodes} episode(s) per scene, seed {c.seed}; "
        f"pile seeds {_base(c.split.seed_base)} + {c.seed}*{SEEDS_PER_RUN} + i, the first "
        f"{c.episodes} that gave a pile (training piles use 63-bit hashed seeds; "
        "results.json lists the seeds). Every policy ran on the same piles.",
        "Success rate = successful retrievals / attempts (retrievals and failed "
        "adaptations, each of which ends its episode), 95 % Wilson interval; "
        "decision s = the policy's mean time per step.",
        "",
    ]
    if c.held_out_category:
        head.insert(3, f"Piles of the held-out category `{c.held_out_category}` only.")
    if c.journal_only:
        done = ", ".join(f"{scene} {len(next(iter(r.values()))['episodes'])}"
                         for scene, r in report.results.items())
        head.insert(2, f"**Interim report** from the run's journal: {done} of the "
                       f"{c.episodes} piles per scene done.")
    for scene, skipped in report.skipped.items():
        if skipped:
            # Counted, not named: a replaced seed is no pile of this report (results.json
            # keeps them, with the reason, under seeds.skipped).
            head.insert(-1, f"{scene}: {len(skipped)} seed(s) gave no acceptable pile and were "
                            "replaced by the next ones (see results.json).")
    rows = [list(_COLUMNS)] + _rows(report)
    table = ["| " + " | ".join(rows[0]) + " |", "|" + "---|" * len(_COLUMNS)]
    table += ["| " + " | ".join(r) + " |" for r in rows[1:]]
    return "\n".join(head + table) + "\n"


def write_report(report: EvalReport, out: os.PathLike | str) -> dict[str, pathlib.Path]:
    """``results.json`` and ``results.md`` (and figures if configured) under ``out``."""
    out = pathlib.Path(out)
    paths = {"json": out / "results.json", "markdown": out / "results.md"}
    atomic_write_text(paths["json"],
                      json.dumps(report.to_dict(), indent=1, sort_keys=True) + "\n")
    atomic_write_text(paths["markdown"], _markdown(report))
    if report.config.figures:
        from ..figures import make_figures

        for k, p in make_figures(report, out / "figures").items():
            paths[f"figure:{k}"] = p
    return paths
