"""What a user sees: progress with total and ETA, AUROC explained, honest figures, a report
that names no replaced seed, a resume with other settings refused."""

from __future__ import annotations

import math

import numpy as np
import pytest

from affordance.progress import Progress, format_auroc, format_duration


def test_progress_has_total_elapsed_and_eta():
    now = [100.0]
    p = Progress(4, clock=lambda: now[0])
    now[0] += 10
    assert p.step("episode 1") == "[1/4, 10s elapsed, ETA 30s] episode 1"
    now[0] += 190
    assert p.step("episode 2") == "[2/4, 3m20s elapsed, ETA 3m20s] episode 2"
    assert format_duration(7300) == "2h01m" and format_duration(math.inf) == "?"
    with pytest.raises(ValueError):
        Progress(0)


def test_auroc_nan_is_explained():
    assert format_auroc(float("nan")) == "undefined: held-out labels are all one class"
    assert format_auroc(0.71234) == "0.712"


def _captured(monkeypatch):
    import affordance.figures as F

    figs = []
    monkeypatch.setattr(F, "_save", lambda fig, path: figs.append(fig) or path)
    return F, figs


def test_heat_maps_use_a_fixed_scale_and_print_the_range(monkeypatch):
    from types import SimpleNamespace

    from affordance.pipeline import heatmap_figure

    F, figs = _captured(monkeypatch)
    pts = np.random.default_rng(0).random((50, 3))
    scores = np.linspace(0.5686, 0.5720, 50)
    maps = SimpleNamespace(points=pts, retrieval=scores, pick=None, place=None, p_high=0.0,
                           pick_index=None)
    F.affordance_heatmaps([("before", maps)], "x.png")
    ax = figs[0].axes[0]
    assert "range [0.5686, 0.5720]" in ax.get_title()
    norm = ax.collections[0].norm
    assert (norm.vmin, norm.vmax) == (0.0, 1.0)
    fig = heatmap_figure(pts, scores, "t")
    norm = fig.axes[0].collections[0].norm
    assert (norm.vmin, norm.vmax) == (0.0, 1.0)


def test_bars_are_labelled_successes_over_attempts(monkeypatch):
    F, figs = _captured(monkeypatch)
    results = {"sofa": {"full": {"success_rate": 0.5, "ci95": [0.2, 0.8], "successes": 3,
                                 "attempts": 6, "retrievals": 5}}}
    F.success_bars(results, "x.png")
    assert [t.get_text() for t in figs[0].axes[0].texts] == ["3/6"]


def test_results_md_counts_replaced_seeds_without_naming_them():
    from affordance.evaluate import EvalConfig, EvalReport, eval_pile_seed
    from affordance.evaluation.report import _markdown

    cfg = EvalConfig(scenes=("sofa",), policies=("random",), episodes=2)
    bad = eval_pile_seed(0, 0)
    report = EvalReport(cfg, {}, {}, {}, 0.0, {"sofa": [{"pile_seed": bad, "reason": "x"}]})
    md = _markdown(report)
    assert "1 seed(s) gave no acceptable pile and were replaced" in md and str(bad) not in md
    assert report.to_dict()["seeds"]["skipped"]["sofa"][0]["pile_seed"] == bad  # kept there


def test_resume_with_other_settings_is_refused_with_one_line(tmp_path, capsys):
    import affordance.data as D
    import affordance.train as T

    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    with D.ShardWriter(root, "retrieval", shard_size=8) as w:
        for pile in range(4):
            pts = rng.random((64, 3)).astype(np.float32)
            w.add(D.RetrievalSample(points=pts, garment_ids=np.zeros(64, np.int16),
                                    categories=("top",), action_point=pts[1], label=pile % 2,
                                    scene="washer", pile_seed=pile, action_index=1))
    args = ["--module", "retrieval", "--data", str(root), "--out", str(tmp_path / "run"),
            "--model-size", "tiny", "--batch-size", "4", "--no-progress"]
    assert T.main(args + ["--epochs", "1"]) == 0
    capsys.readouterr()
    assert T.main(args + ["--epochs", "2", "--resume", "--lr", "0.01"]) == 2
    err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    assert len(err) == 1 and "--resume with other settings" in err[0] and "lr 0.0008 -> 0.01" \
        in err[0], err
    assert T.main(args + ["--epochs", "2", "--resume"]) == 0  # the same settings resume


def test_figures_skip_the_after_map_of_an_adaptation_that_left_nothing_in_view(tmp_path):
    from types import SimpleNamespace

    from affordance import figures as F
    from affordance.policy import AffordanceMaps

    pts = np.random.default_rng(0).random((40, 3))
    seen = []

    def maps(obs):
        if len(obs.points) == 0:
            raise ValueError("observation points must be (N, 3) with N > 0")
        seen.append(len(obs.points))
        return AffordanceMaps(pts, np.linspace(0, 1, len(pts)))

    policy = SimpleNamespace(affordance_maps=maps, name="full")
    report = SimpleNamespace(
        results={"sofa": {"full": {"successes": 3, "attempts": 5, "success_rate": 0.6,
                                   "ci95": [0.23, 0.88]}}},
        heatmaps={"sofa": (policy, SimpleNamespace(points=pts),
                           SimpleNamespace(points=np.zeros((0, 3))))})
    paths = F.make_figures(report, tmp_path)
    assert paths["heatmap:sofa"].exists() and seen == [40]  # the before map alone
