"""Progress reporting: bars with totals and ETA, the first-compile note, pile stages."""

from taichi_garment import progress


def test_bar_shows_total_and_eta(capsys):
    b = progress.bar("retrieving", total=4.31, unit="s simulated", decimals=2, leave=True)
    b.update(1.2345)
    b.refresh()
    b.close()
    err = capsys.readouterr().err
    assert "retrieving" in err and "1.23/4.31 s simulated" in err and "<" in err  # ETA


def test_compile_note_only_without_cached_kernels(capsys, monkeypatch):
    monkeypatch.setattr(progress, "kernels_cached", lambda: False)
    assert progress.note_first_compile() is True
    assert capsys.readouterr().err.strip() == progress.COMPILE_NOTE
    monkeypatch.setattr(progress, "kernels_cached", lambda: True)
    assert progress.note_first_compile() is False
    assert capsys.readouterr().err == ""


def test_kernels_cached_reads_the_offline_cache(ti_cpu, tmp_path, monkeypatch):
    import taichi as ti

    cfg = ti.lang.impl.current_cfg()
    monkeypatch.setattr(cfg, "offline_cache_file_path", str(tmp_path))
    assert progress.kernels_cached() is False
    (tmp_path / "Tabc.tic").write_bytes(b"kernel")
    assert progress.kernels_cached() is True


def test_pile_progress_bar_follows_stages(capsys):
    from scenes.build import pile_progress
    from scenes.pile import _PROGRESS, reporting_to

    bar, report = pile_progress("building washer pile")
    report("dropping 3 garments", 0, 4)
    report("dropped top (1/3)", 1, 4)
    assert (bar.n, bar.total) == (1, 4)
    report("attempt 1: spilled; redrawing", 0, None)  # a redraw starts again
    assert (bar.n, bar.total) == (0, 4)
    bar.close()
    assert "building washer pile" in capsys.readouterr().err
    seen = []
    with reporting_to(lambda *a: seen.append(a)):
        _PROGRESS.get()("x", 1, 2)
    assert seen == [("x", 1, 2)] and _PROGRESS.get() is None
