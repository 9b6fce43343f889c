"""How coarse may the garments of the learning data be? A study at several resolutions.

Usage::

    python -m affordance.resolution --scene sofa --scales 1 2 3 --piles 2 \\
        --points-per-garment 2 --out runs/resolution/sofa

For each resolution scale (a multiple of every category's default edge length, the scene's
``resolution_scale``) and each pile seed ``seed .. seed + piles - 1`` it builds the scene's
default pile (3-5 garments), records which garments rest on which (the judge's
:func:`~scenes.judge.support_relation`) and how much of each the camera sees, then tries
``points_per_garment`` random retrievals on every garment, each from the same snapshot.
A seed's first pile attempt draws the same garments and drop poses at every scale, but a
pile rejected at one scale and not at another is redrawn into other garments; so garments
are compared across scales only in piles of the same seed with the same categories in the
same order ("comparable piles"), garment ``g`` with garment ``g``.

What it reports per scale (``summary.md`` / ``summary.json`` and stdout): particles, the
wall time of a pile build and of a retrieval, the success rate, the success rate of the
garments nothing rests on against the covered ones (the hidden-garment structure the
learned policy has to find), how often the points of one garment disagree (the part of
the label a point, not a garment, decides), and against the finest scale studied: the
share of (pile, garment) pairs of comparable piles whose covered / uncovered state and
whose majority outcome agree. A coarser scale keeps the structure when its contrasts and
agreement stay close to the finest scale's.

One record per pile goes into ``records.json`` (rewritten atomically after each pile), so
an interrupted study resumes where it stopped; a rerun with other settings is refused.
"""

from __future__ import annotations

import collections
import dataclasses
import json
import math
import pathlib
import statistics
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from taichi_garment.atomic import atomic_write_text

RECORDS = "records.json"
STUDY_FORMAT = "taichi-garment-resolution-study"


class StudyError(ValueError):
    """Unusable study input (bad setting, an output folder of another study)."""


@dataclasses.dataclass(frozen=True)
class StudyConfig:
    """One resolution study. ``scales``: multiples of each category's default edge length."""

    scene: str
    out: str
    scales: tuple[float, ...] = (1.0, 2.0, 3.0)
    piles: int = 2
    points_per_garment: int = 2
    seed: int = 0
    garments: int | None = None

    def __post_init__(self) -> None:
        from scenes.config import RESOLUTION_SCALE_RANGE, pile_settings_problem, scene_names

        if self.scene not in scene_names():
            raise StudyError(f"unknown scene {self.scene!r}; valid: {', '.join(scene_names())}")
        lo, hi = RESOLUTION_SCALE_RANGE
        scales = tuple(float(s) for s in self.scales)
        if not scales or not all(math.isfinite(s) and lo <= s <= hi for s in scales):
            raise StudyError(f"--scales must be numbers in [{lo:g}, {hi:g}], got {self.scales}")
        if len(set(scales)) != len(scales):
            raise StudyError(f"--scales repeats a scale: {self.scales}")
        object.__setattr__(self, "scales", tuple(sorted(scales)))
        if self.piles < 1 or self.points_per_garment < 1:
            raise StudyError("--piles and --points-per-garment must be >= 1")
        if self.seed < 0:
            raise StudyError(f"--seed must be >= 0, got {self.seed}")
        problem = pile_settings_problem(garments=self.garments)
        if problem:
            raise StudyError(problem)

    def settings(self) -> dict[str, Any]:
        """What decides a record (a resumed study must match it; scales may be added)."""
        return {"scene": self.scene, "points_per_garment": self.points_per_garment,
                "garments": self.garments}

    def plan(self) -> list[tuple[float, int]]:
        """(scale, pile seed) of every pile, finest scale first."""
        return [(s, self.seed + i) for s in self.scales for i in range(self.piles)]


# One pile ----------------------------------------------------------------------------------
def study_pile(config: StudyConfig, scale: float, pile_seed: int, *,
               on_retrieval=None) -> dict[str, Any]:
    """Build one pile at ``scale`` and try every garment's retrievals: one record.
    ``on_retrieval()`` is called after each retrieval (progress)."""
    from scenes.config import get_scene
    from scenes.env import GarmentPileEnv
    from scenes.pile import PileError
    from taichi_garment.diagnostics import model_crossings

    scene = get_scene(config.scene).replace(resolution_scale=scale)
    env = GarmentPileEnv(scene, seed=pile_seed, garments=config.garments)
    record: dict[str, Any] = {"scale": scale, "pile_seed": pile_seed}
    t0 = time.perf_counter()
    try:
        obs = env.reset()
    except PileError as e:
        return {**record, "error": str(e), "build_s": time.perf_counter() - t0}
    pile = env.pile
    record["build_s"] = time.perf_counter() - t0
    record["particles"] = int(pile.model.num_particles)
    record["attempts"] = int(pile.attempts)
    record["crossings"] = int(model_crossings(
        pile.model, pile.positions(), pile.control.garment_enabled).count)
    support = env.support_relation()
    ids = np.asarray(obs.garment_ids)
    record["garments"] = [
        {"index": g, "category": obs.categories[g], "visible_points": int((ids == g).sum()),
         "resting_on_it": len(support.get(g, ()))}
        for g in env.garments_left_ids
    ]
    snap = env.snapshot()
    rng = np.random.default_rng([config.seed, pile_seed, round(scale * 1000)])
    tries = []
    for g in env.garments_left_ids:
        points = np.flatnonzero(ids == g)
        if len(points) == 0:
            continue  # hidden from the camera: no policy can grasp it
        k = min(config.points_per_garment, len(points))
        for i in rng.choice(points, size=k, replace=False):
            env.restore(snap)
            t = time.perf_counter()
            out = env.retrieve(obs.points[int(i)])
            tries.append({"garment": g, "point": int(i), "target": out.target,
                          "success": bool(out.success),
                          "reason": out.reason.value, "wall_s": time.perf_counter() - t,
                          "sim_s": float(out.sim_time)})
            if on_retrieval is not None:
                on_retrieval()
    record["retrievals"] = tries
    return record


# Summary -----------------------------------------------------------------------------------
def _rate(flags: Sequence[bool]) -> float | None:
    return float(np.mean(flags)) if len(flags) else None


def _garment_outcomes(record: dict[str, Any]) -> dict[int, list[bool]]:
    out: dict[int, list[bool]] = {}
    for t in record.get("retrievals", []):
        out.setdefault(int(t["garment"]), []).append(bool(t["success"]))
    return out


def summarize(records: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per scale (finest first): the figures the module docstring lists."""
    built = [r for r in records if "error" not in r]
    by_scale: dict[float, list[dict[str, Any]]] = {}
    for r in sorted(records, key=lambda r: (r["scale"], r["pile_seed"])):
        by_scale.setdefault(float(r["scale"]), []).append(r)
    finest_scale = min(by_scale, default=None)
    finest = {r["pile_seed"]: r for r in built if r["scale"] == finest_scale}
    rows = []
    for scale, recs in by_scale.items():
        coarser = scale != finest_scale  # compared with the finest; None for the finest
        ok = [r for r in recs if "error" not in r]
        tries = [t for r in ok for t in r["retrievals"]]
        covered, free, mixed, garments, comparable = [], [], 0, 0, 0
        agree_cover, agree_outcome = [], []
        for r in ok:
            outcomes = _garment_outcomes(r)
            ref = finest.get(r["pile_seed"])
            if ref is not None and _categories(ref) != _categories(r):
                ref = None  # redrawn at one of the scales: other garments
            comparable += ref is not None and ref is not r
            ref_out = _garment_outcomes(ref) if ref is not None else {}
            ref_cov = ({g["index"]: g["resting_on_it"] > 0 for g in ref["garments"]}
                       if ref is not None else {})
            for g in r["garments"]:
                flags = outcomes.get(g["index"], [])
                (covered if g["resting_on_it"] else free).extend(flags)
                if flags:
                    garments += 1
                    mixed += len(set(flags)) > 1
                if ref is not None and g["index"] in ref_cov:
                    agree_cover.append(ref_cov[g["index"]] == (g["resting_on_it"] > 0))
                    if flags and ref_out.get(g["index"]):
                        agree_outcome.append(
                            (np.mean(flags) >= 0.5) == (np.mean(ref_out[g["index"]]) >= 0.5))
        walls = [t["wall_s"] for t in tries]
        rows.append({
            "scale": scale,
            "piles": len(ok),
            "piles_failed": len(recs) - len(ok),
            "particles": statistics.median([r["particles"] for r in ok]) if ok else None,
            "crossings_settled": [r["crossings"] for r in ok],
            "build_s_median": statistics.median([r["build_s"] for r in ok]) if ok else None,
            "retrievals": len(tries),
            "retrieval_wall_s_min": min(walls) if walls else None,
            "retrieval_wall_s_median": statistics.median(walls) if walls else None,
            "sim_s_median": statistics.median([t["sim_s"] for t in tries]) if tries else None,
            "success": _rate([t["success"] for t in tries]),
            "success_uncovered": _rate(free),
            "success_covered": _rate(covered),
            "covered_share": _rate([g["resting_on_it"] > 0 for r in ok for g in r["garments"]]),
            "mixed_garments": mixed / garments if garments else None,
            "comparable_piles": comparable if coarser else None,
            "agree_covered_vs_finest": _rate(agree_cover) if coarser else None,
            "agree_outcome_vs_finest": _rate(agree_outcome) if coarser else None,
            "reasons": dict(sorted(collections.Counter(t["reason"] for t in tries).items())),
        })
    return rows


def _categories(record: dict[str, Any]) -> list[str]:
    return [g["category"] for g in sorted(record["garments"], key=lambda g: g["index"])]


def _fmt(x, spec: str = ".2f") -> str:
    return "-" if x is None else format(x, spec)


def summary_markdown(config: StudyConfig, rows: Sequence[dict[str, Any]]) -> str:
    head = ("| scale | piles | particles | build s | retrieval wall s min / median | "
            "sim s | success | uncovered / covered garments | covered share | "
            "mixed garments | comparable piles | agree with finest: covered / outcome |")
    lines = [f"# Resolution study: {config.scene}, pile seeds {config.seed}-"
             f"{config.seed + config.piles - 1}, {config.points_per_garment} points per garment",
             "", head, "|" + "---|" * (head.count("|") - 1)]
    for r in rows:
        failed = f" (+{r['piles_failed']} failed)" if r["piles_failed"] else ""
        cells = [
            f"{r['scale']:g}", f"{r['piles']}{failed}", _fmt(r["particles"], ".0f"),
            _fmt(r["build_s_median"], ".0f"),
            f"{_fmt(r['retrieval_wall_s_min'], '.1f')} / "
            f"{_fmt(r['retrieval_wall_s_median'], '.1f')}",
            _fmt(r["sim_s_median"]), f"{_fmt(r['success'])} ({r['retrievals']})",
            f"{_fmt(r['success_uncovered'])} / {_fmt(r['success_covered'])}",
            _fmt(r["covered_share"]), _fmt(r["mixed_garments"]),
            _fmt(r["comparable_piles"], "d"),
            f"{_fmt(r['agree_covered_vs_finest'])} / {_fmt(r['agree_outcome_vs_finest'])}",
        ]
        lines.append("| " + " | ".join(cells) + " |")
    lines.append("")
    for r in rows:
        reasons = ", ".join(f"{k} {v}" for k, v in r["reasons"].items())
        lines.append(f"- scale {r['scale']:g}: {reasons}; settled crossings "
                     f"{r['crossings_settled']}")
    return "\n".join(lines) + "\n"


# The run -----------------------------------------------------------------------------------
def _load_records(path: pathlib.Path, config: StudyConfig) -> list[dict[str, Any]]:
    if not path.is_file():
        return []
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise StudyError(f"{path}: unreadable study records ({e})") from None
    if doc.get("format") != STUDY_FORMAT:
        raise StudyError(f"{path}: not a resolution study's records")
    if doc.get("settings") != config.settings():
        raise StudyError(f"{path.parent}: a study with other settings ({doc.get('settings')}); "
                         "use another --out")
    return list(doc["records"])


def _save_records(path: pathlib.Path, config: StudyConfig, records) -> None:
    doc = {"format": STUDY_FORMAT, "settings": config.settings(), "records": list(records)}
    atomic_write_text(path, json.dumps(doc, indent=1) + "\n")


def run_study(config: StudyConfig, *, progress: bool = True) -> list[dict[str, Any]]:
    """Every pile of the plan not already in ``out/records.json``; then the summary files.
    Returns the summary rows."""
    import taichi_garment as tg
    from taichi_garment.progress import bar, note_first_compile

    out = pathlib.Path(config.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / RECORDS
    records = _load_records(path, config)
    done = {(float(r["scale"]), int(r["pile_seed"])) for r in records}
    todo = [key for key in config.plan() if key not in done]
    tg.ensure_init("auto")
    if todo and progress:
        note_first_compile()
    # Retrievals per pile are only known once it is built: the bar counts piles and shows
    # the retrievals inside the current one.
    meter = bar("piles", total=len(todo), unit="pile") if progress and todo else None
    for scale, seed in todo:
        count = [0]

        def tick(count=count, scale=scale, seed=seed):
            count[0] += 1
            if meter is not None:
                meter.set_postfix_str(f"scale {scale:g} seed {seed}: {count[0]} retrievals")

        records.append(study_pile(config, scale, seed, on_retrieval=tick))
        _save_records(path, config, records)
        if meter is not None:
            meter.update(1)
    if meter is not None:
        meter.close()
    rows = summarize([r for r in records if float(r["scale"]) in config.scales
                      and config.seed <= int(r["pile_seed"]) < config.seed + config.piles])
    atomic_write_text(out / "summary.json", json.dumps(rows, indent=1) + "\n")
    atomic_write_text(out / "summary.md", summary_markdown(config, rows))
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import (
        CommandParser,
        add_garments_argument,
        add_out_argument,
        add_scene_argument,
        add_seed_argument,
        check_scene,
        parse_command_line,
    )
    from scenes.config import RESOLUTION_SCALE_RANGE
    from taichi_garment.validation import CliError, float_range, int_range

    p = CommandParser(prog="python -m affordance.resolution",
                      description="Success structure of retrievals at several garment "
                                  "resolutions (which is the coarsest the data may use).")
    add_scene_argument(p)
    add_seed_argument(p, help="first pile seed >= 0 (default 0)")
    add_garments_argument(p)
    p.add_argument("--scales", type=float_range(*RESOLUTION_SCALE_RANGE, "x the default"),
                   nargs="+", default=[1.0, 2.0, 3.0],
                   help="resolution scales: multiples of each category's default edge "
                        "length (default 1 2 3)")
    p.add_argument("--piles", type=int_range(1), default=2, help="piles per scale (default 2)")
    p.add_argument("--points-per-garment", type=int_range(1), default=2,
                   help="random retrievals per garment of each pile (default 2)")
    add_out_argument(p, required=True)
    p.add_argument("--json", action="store_true", help="print the summary as JSON")
    args, status = parse_command_line(p, argv)
    if args is None:
        return status
    try:
        check_scene(args)
        config = StudyConfig(scene=args.scene, out=str(args.out), scales=tuple(args.scales),
                             piles=args.piles, points_per_garment=args.points_per_garment,
                             seed=args.seed, garments=args.garments)
        if args.out.exists() and not args.out.is_dir():
            raise StudyError(f"{args.out}: not a directory")
        _load_records(args.out / RECORDS, config)  # refuse another study's folder first
    except (CliError, StudyError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    rows = run_study(config)
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print(summary_markdown(config, rows), end="")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
