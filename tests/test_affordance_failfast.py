"""Every affordance CLI checks its paths and arguments before any work: one line, exit 2."""

from __future__ import annotations

import os

import numpy as np
import pytest

import affordance.data as D
import affordance.dataset as DS


def _run(main, argv, capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    code = main(argv)
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
    return code, lines


def _sample(rng, pile: int, n: int = 64) -> D.RetrievalSample:
    pts = rng.random((n, 3)).astype(np.float32)
    return D.RetrievalSample(points=pts, garment_ids=np.zeros(n, np.int16), categories=("top",),
                             action_point=pts[3], label=pile % 2, scene="washer",
                             pile_seed=pile, action_index=3)


@pytest.fixture
def dataset(tmp_path):
    rng = np.random.default_rng(0)
    root = tmp_path / "ds"
    with D.ShardWriter(root, "retrieval", shard_size=4) as w:
        for pile in range(4):
            w.add(_sample(rng, pile))
    return root


@pytest.fixture
def a_file(tmp_path):
    path = tmp_path / "notes.txt"
    path.write_text("not a folder")
    return path


@pytest.fixture
def no_work(monkeypatch):
    """Any simulation or training reached would be a bug: make it loud, not slow."""
    import affordance.collect_job as CJ
    import affordance.train as T
    import taichi_garment

    def boom(*a, **k):
        pytest.fail("work started before the arguments were checked")

    monkeypatch.setattr(taichi_garment, "init", boom)
    monkeypatch.setattr(taichi_garment, "ensure_init", boom)
    monkeypatch.setattr(CJ, "collect_pile", boom)
    monkeypatch.setattr(T, "fit", boom)


def _train_args(data, out):
    return ["--module", "retrieval", "--data", str(data), "--out", str(out),
            "--model-size", "tiny", "--no-progress"]


def test_train_out_is_an_existing_file(dataset, a_file, no_work, capsys):
    from affordance.train import main

    code, err = _run(main, _train_args(dataset, a_file), capsys)
    assert code == 2 and len(err) == 1 and "is an existing file; give a folder" in err[0]


def test_train_out_is_someone_elses_folder(dataset, a_file, no_work, capsys):
    from affordance.train import main

    code, err = _run(main, _train_args(dataset, a_file.parent), capsys)
    assert code == 2 and len(err) == 1 and "is a non-empty folder without last.pt" in err[0]


def test_train_out_read_only(dataset, tmp_path, no_work, capsys, monkeypatch):
    from affordance.train import main

    out = tmp_path / "ro"
    out.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(out) else real(p, m))
    code, err = _run(main, _train_args(dataset, out), capsys)
    assert code == 2 and len(err) == 1 and "no permission to write" in err[0]


def test_train_data_is_a_file(a_file, tmp_path, no_work, capsys):
    from affordance.train import main

    code, err = _run(main, _train_args(a_file, tmp_path / "run"), capsys)
    assert code == 2 and len(err) == 1
    assert "is a file, not a dataset directory" in err[0] and "no such" not in err[0]


def test_random_bytes_shard_is_one_clear_line(dataset, tmp_path, capsys, monkeypatch):
    import affordance.train as T

    shard = sorted(dataset.glob("shard-*.npz"))[0]
    shard.write_bytes(np.random.default_rng(1).bytes(4096))
    monkeypatch.setattr(T, "fit", lambda *a, **k: pytest.fail("trained on a bad shard"))
    for main, argv in ((T.main, _train_args(dataset, tmp_path / "run")),
                       (DS.main, ["stats", str(dataset)])):
        code, err = _run(main, argv, capsys)
        assert code == 2 and len(err) == 1, err
        assert "not an npz shard" in err[0] and "pickle" not in err[0], err


def test_dataset_stats_on_a_file(a_file, capsys):
    code, err = _run(DS.main, ["stats", str(a_file)], capsys)
    assert code == 2 and len(err) == 1 and "is a file, not a dataset directory" in err[0]


@pytest.mark.parametrize("target, message", [
    ("{file}", "is an existing file; give a folder"),
    ("{file}/sub", "is a file, not a folder"),
    ("{tmp}", "is a non-empty folder without"),
])  # fmt: skip
def test_collect_out_checked_before_any_pile(target, message, a_file, no_work, capsys):
    from affordance.collect import main

    out = target.format(file=a_file, tmp=a_file.parent)
    code, err = _run(main, ["--scene", "washer", "--out", out, "--piles", "1"], capsys)
    assert code == 2 and len(err) == 1 and message in err[0], err


def test_collect_out_read_only(tmp_path, no_work, capsys, monkeypatch):
    from affordance.collect import main

    out = tmp_path / "ro"
    out.mkdir()
    real = os.access
    monkeypatch.setattr(os, "access", lambda p, m: False if str(p) == str(out) else real(p, m))
    code, err = _run(main, ["--scene", "washer", "--out", str(out), "--piles", "1"], capsys)
    assert code == 2 and len(err) == 1 and "no permission to write" in err[0]


@pytest.mark.parametrize("target, message", [
    ("{file}", "is an existing file; give a folder"),
    ("{tmp}", "is a non-empty folder without"),
])  # fmt: skip
def test_pipeline_out_checked_before_any_pile(target, message, a_file, no_work, capsys):
    from affordance.pipeline import main

    out = target.format(file=a_file, tmp=a_file.parent)
    code, err = _run(main, ["washer", "--small", "--out", out], capsys)
    assert code == 2 and len(err) == 1 and message in err[0], err


def test_evaluate_out_checked_before_any_pile(a_file, no_work, capsys, monkeypatch):
    import affordance.evaluate as E

    monkeypatch.setattr(E, "evaluate", lambda *a, **k: pytest.fail("simulated"))
    code, err = _run(E.main, ["sofa", "--policy", "random", "--out", str(a_file)], capsys)
    assert code == 2 and len(err) == 1 and "is an existing file; give a folder" in err[0]


def test_failed_evaluation_leaves_nothing_and_keeps_the_old_report(tmp_path, no_work, capsys,
                                                                   monkeypatch):
    import affordance.evaluate as E

    out = tmp_path / "eval"
    out.mkdir()
    (out / "results.json").write_text('{"old": true}')

    def half_written(report, where):
        (where / "results.json").write_text("{half")
        raise ValueError("No space left on device (test)")

    monkeypatch.setattr(E, "evaluate", lambda *a, **k: object())
    monkeypatch.setattr(E, "write_report", half_written)
    code, err = _run(E.main, ["sofa", "--policy", "random", "--out", str(out)], capsys)
    assert code == 2 and err == ["error: No space left on device (test)"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["eval"]  # no staging folder left
    assert (out / "results.json").read_text() == '{"old": true}'


def test_an_interrupted_evaluation_says_how_to_go_on_in_one_line(tmp_path, no_work, capsys,
                                                                  monkeypatch):
    import affordance.evaluate as E

    def interrupted(*a, **k):
        raise KeyboardInterrupt

    monkeypatch.setattr(E, "evaluate", interrupted)
    out = tmp_path / "eval"
    code, err = _run(E.main, ["sofa", "--policy", "random", "--out", str(out)], capsys)
    assert code == 130 and len(err) == 1 and "rerun the same command" in err[0], err
    assert str(tmp_path / ".eval.piles") in err[0]
    assert not out.exists() and not list(tmp_path.glob(".eval.*.tmp"))  # nothing staged left


def test_an_interim_report_without_a_journal_is_one_line_and_leaves_nothing(tmp_path, no_work,
                                                                            capsys):
    import affordance.evaluate as E

    out = tmp_path / "eval"
    code, err = _run(E.main, ["sofa", "--policy", "random", "--out", str(out),
                              "--journal-only"], capsys)
    assert code == 2 and len(err) == 1 and "no journal of an evaluation" in err[0], err
    assert str(tmp_path / ".eval.piles") in err[0]
    assert not out.exists() and not (tmp_path / ".eval.piles").exists()


def test_a_sigterm_leaves_no_staging_folder(tmp_path, checkout_env):
    # kill / a scheduler's stop: Python would end without cleanup; an open OutputStage
    # turns the signal into SystemExit, so its half-written staging folder goes too.
    import signal
    import subprocess
    import sys

    script = (
        "import sys, time\n"
        "from taichi_garment.validation import OutputStage\n"
        "with OutputStage(sys.argv[1]) as stage:\n"
        "    (stage.path / 'results.json').write_text('{half')\n"
        "    print('staged', flush=True)\n"
        "    time.sleep(60)\n"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(tmp_path / "eval")],
                            stdout=subprocess.PIPE, text=True, env=checkout_env)
    try:
        assert proc.stdout.readline().strip() == "staged"
        assert len(list(tmp_path.iterdir())) == 1  # the staging folder, while it runs
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=30) == 128 + signal.SIGTERM
    finally:
        proc.kill()
    assert list(tmp_path.iterdir()) == []
