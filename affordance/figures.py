"""Figures of an evaluation (matplotlib, Agg: no display needed).

* :func:`affordance_heatmaps`: retrieval, pick and place affordance over the observed point
  cloud, seen from the scene camera, before and after an adaptation step.
* :func:`success_bars`: per scene, success rate by policy with 95 % Wilson intervals.
* :func:`rounds_curve`: success rate against adaptation rounds 0-3 (the ``rounds-k``
  policies; ``no-adaptation`` stands in for 0 and ``full`` for 3 where those are missing),
  with ``random-adaptation`` as the paper's "3-rand" reference line.

:func:`make_figures` writes all that a report supports (``python -m affordance.evaluate
--figures``).
"""

from __future__ import annotations

import math
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402  (after choosing the backend)
import numpy as np  # noqa: E402

from taichi_garment.atomic import atomic_write  # noqa: E402

__all__ = ["view_basis", "project", "affordance_heatmaps", "success_bars", "rounds_curve",
           "make_figures"]


def view_basis(yaw_deg: float = 0.0, pitch_deg: float = 90.0) -> np.ndarray:
    """(3, 3) rows right, up, forward of a camera with this yaw and downward pitch (the
    convention of :meth:`taichi_garment.camera.Camera.from_position_pitch`)."""
    yaw, pitch = math.radians(yaw_deg), math.radians(pitch_deg)
    forward = np.array([math.cos(pitch) * math.cos(yaw), math.cos(pitch) * math.sin(yaw),
                        -math.sin(pitch)])
    up = np.array([math.sin(pitch) * math.cos(yaw), math.sin(pitch) * math.sin(yaw),
                   math.cos(pitch)])
    return np.stack([np.cross(forward, up), up, forward])


def project(points: np.ndarray, basis: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Image-plane coordinates (N, 2) and a far-to-near drawing order (so that near points,
    the ones the camera sees, are painted last)."""
    q = np.asarray(points, dtype=np.float64) @ basis.T
    return q[:, :2], np.argsort(-q[:, 2], kind="stable")


def _save(fig, path: os.PathLike | str) -> pathlib.Path:
    path = pathlib.Path(path)
    try:  # a reader never sees half an image
        return atomic_write(path, lambda f: fig.savefig(f, dpi=110, format=path.suffix[1:]))
    finally:
        plt.close(fig)


def affordance_heatmaps(rows: Sequence[tuple[str, Any]], path: os.PathLike | str, *,
                        basis: np.ndarray | None = None, title: str = "") -> pathlib.Path:
    """One row per ``(label, AffordanceMaps)``; columns retrieval, pick, place (scores in
    [0, 1]; a blank panel where a module is absent). The argmax of each map is circled,
    and the pick point is marked on the place map it conditions."""
    basis = view_basis() if basis is None else basis
    cols = ("retrieval", "pick", "place")
    fig, axes = plt.subplots(len(rows), 3, figsize=(12, 3.8 * len(rows)), squeeze=False)
    sc = None
    for r, (label, maps) in enumerate(rows):
        uv, order = project(maps.points, basis)
        for c, col in enumerate(cols):
            ax = axes[r, c]
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if c == 0:
                ax.set_ylabel(label)
            scores = getattr(maps, col)
            if scores is None:
                ax.set_title(f"{col} (not used)")
                ax.scatter(uv[order, 0], uv[order, 1], s=2, c="0.8")
                continue
            sc = ax.scatter(uv[order, 0], uv[order, 1], s=3, c=scores[order], cmap="viridis",
                            vmin=0.0, vmax=1.0)
            best = int(np.argmax(scores))
            ax.scatter(*uv[best], s=120, facecolors="none", edgecolors="red", linewidths=1.5)
            # On a line of its own: on one line the retrieval title ran into the pick's.
            extra = f"\nP_high {maps.p_high:.2f}" if col == "retrieval" else ""
            # The colour scale is fixed to [0, 1] (maps compare across panels and runs);
            # the title gives the range the scores actually span.
            ax.set_title(f"{col} (range [{scores.min():.4f}, {scores.max():.4f}]){extra}",
                         fontsize=10)
            if col == "place" and maps.pick_index is not None:
                ax.scatter(*uv[maps.pick_index], s=80, marker="x", c="white")
    if sc is not None:
        fig.colorbar(sc, ax=axes.ravel().tolist(), shrink=0.8, label="affordance")
    if title:
        fig.suptitle(title)
    return _save(fig, path)


def _rate(s: Mapping[str, Any]) -> tuple[float, float, float]:
    if s.get("success_rate") is None:
        return (math.nan, math.nan, math.nan)
    lo, hi = s["ci95"]
    return (float(s["success_rate"]), float(lo), float(hi))


def success_bars(results: Mapping[str, Mapping[str, Mapping[str, Any]]],
                 path: os.PathLike | str) -> pathlib.Path:
    """``results``: scene -> policy -> summary (``success_rate``, ``ci95``, ``successes``,
    ``attempts``); each bar is labelled successes/attempts."""
    scenes = list(results)
    fig, axes = plt.subplots(1, len(scenes), figsize=(max(5.0, 1.0 + 0.7 * max(
        len(v) for v in results.values())) * len(scenes), 4.2), squeeze=False)
    for ax, scene in zip(axes[0], scenes):
        names = list(results[scene])
        rates = np.array([_rate(results[scene][n]) for n in names])
        x = np.arange(len(names))
        ax.bar(x, np.nan_to_num(rates[:, 0]), color="tab:blue", alpha=0.8)
        err = np.nan_to_num(np.abs(rates[:, 1:].T - rates[:, 0]))
        ax.errorbar(x, np.nan_to_num(rates[:, 0]), yerr=err, fmt="none", ecolor="k", capsize=3)
        for xi, n in zip(x, names):
            s = results[scene][n]
            # The rate's own numerator and denominator: successes / attempts.
            ax.text(xi, 0.01, f"{s['successes']}/{s['attempts']}", ha="center", va="bottom",
                    fontsize=7)
        ax.set_xticks(x, names, rotation=35, ha="right")
        ax.set_ylim(0, 1)
        ax.set_ylabel("retrieval success rate")
        ax.set_title(scene)
        ax.grid(axis="y", alpha=0.3)
    fig.tight_layout()
    return _save(fig, path)


def _rounds_points(per: Mapping[str, Mapping[str, Any]]) -> dict[int, Mapping[str, Any]]:
    pts = {k: per[f"rounds-{k}"] for k in range(4) if f"rounds-{k}" in per}
    if 0 not in pts and "no-adaptation" in per:
        pts[0] = per["no-adaptation"]
    if 3 not in pts and "full" in per:
        pts[3] = per["full"]
    return dict(sorted(pts.items()))


def rounds_curve(results: Mapping[str, Mapping[str, Mapping[str, Any]]],
                 path: os.PathLike | str) -> pathlib.Path | None:
    """Success against the adaptation-round cap; None when no scene has two round counts."""
    series = {scene: _rounds_points(per) for scene, per in results.items()}
    series = {s: p for s, p in series.items() if len(p) >= 2}
    if not series:
        return None
    fig, ax = plt.subplots(figsize=(5.5, 4))
    for i, (scene, pts) in enumerate(series.items()):
        ks = np.array(list(pts))
        r = np.array([_rate(v) for v in pts.values()])
        color = f"C{i}"
        ax.plot(ks, r[:, 0], "o-", color=color, label=scene)
        ax.fill_between(ks, r[:, 1], r[:, 2], color=color, alpha=0.15)
        if "random-adaptation" in results[scene]:
            ax.axhline(_rate(results[scene]["random-adaptation"])[0], color=color, ls="--",
                       lw=1, label=f"{scene}: 3 random rounds")
    ax.set_xticks(range(4))
    ax.set_xlabel("adaptation rounds (max per retrieval)")
    ax.set_ylabel("retrieval success rate")
    ax.set_ylim(0, 1)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return _save(fig, path)


def make_figures(report, out: os.PathLike | str) -> dict[str, pathlib.Path]:
    """Every figure ``report`` (an :class:`affordance.evaluate.EvalReport`) supports."""
    from scenes.config import get_scene

    out = pathlib.Path(out)
    paths = {"success": success_bars(report.results, out / "success.png")}
    rounds = rounds_curve(report.results, out / "rounds.png")
    if rounds is not None:
        paths["rounds"] = rounds
    for scene, (policy, before, after) in report.heatmaps.items():
        if after is not None and len(after.points) == 0:
            # The adaptation left nothing in view (its garments thrown or dragged off the
            # fixture): no map to draw after it. It stopped a sofa evaluation at its end.
            after = None
        cam = get_scene(scene).camera
        rows = [("before" if after is not None else "first decision",
                 policy.affordance_maps(before))]
        if after is not None:
            rows.append(("after 1 adaptation", policy.affordance_maps(after)))
        paths[f"heatmap:{scene}"] = affordance_heatmaps(
            rows, out / f"heatmap_{scene}.png", basis=view_basis(cam.yaw_deg, cam.pitch_deg),
            title=f"{scene}: {policy.name}")
    return paths
