"""Collection robustness without the simulator: retries, accepted piles, the lock, the
shard format (one cloud per pile; version 1 shards still read)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from affordance import collect as C
from affordance import collect_job as CJ
from affordance import collect_sink as CS
from affordance import data as D
from affordance import dataset as DS
from affordance.data import RetrievalSample


def _cfg(out, **kw):
    base = dict(scene="washer", piles=3, retrievals_per_pile=2, pick_place_per_pile=0, seed=7,
                num_points=16, progress=False, workers=1)
    return C.CollectConfig(out=str(out), **{**base, **kw})


def _samples(job, n=2):
    pts = np.random.default_rng(job.pile_seed % 1000).random((16, 3)).astype(np.float32)
    return [RetrievalSample(points=pts, garment_ids=np.zeros(16, int), categories=("scarf",),
                            scene=job.scene, pile_seed=job.pile_seed, action_point=pts[i],
                            label=i % 2, action_index=i) for i in range(n)]


@pytest.fixture
def fake_piles(monkeypatch):
    """collect_pile without the simulator; ``behaviour[index]`` says what pile ``index``
    does: "ok", "reject" (no acceptable pile), "flaky" (raises once), "broken" (always)."""
    behaviour: dict[int, str] = {}
    calls: list[int] = []

    def fake(job):
        calls.append(job.index)
        what = behaviour.get(job.index, "ok")
        if what == "broken" or (what == "flaky" and calls.count(job.index) == 1):
            raise RuntimeError(f"solver fault in pile {job.index}")
        res = C.PileResult(job, [], [], {}, {})
        if what == "reject":
            res.skipped = "pile: no acceptable pile in 6 attempts"
        else:
            res.retrieval = _samples(job, job.retrievals)
        return res

    monkeypatch.setattr(CJ, "collect_pile", fake)
    return behaviour, calls


def _accepted(out) -> list[int]:
    ds = DS.ShardDataset(out / "retrieval", "retrieval", split="all")
    return sorted(set(ds.arrays["pile_seed"].tolist()))


def test_a_failing_task_is_retried_and_recorded(tmp_path, fake_piles):
    behaviour, calls = fake_piles
    behaviour[1] = "flaky"
    stats = C.collect(_cfg(tmp_path / "run"))
    assert calls.count(1) == 2 and stats.failed_tries == 1
    assert _accepted(tmp_path / "run") == sorted(C.pile_seed(7, i) for i in range(3))
    record = json.loads((tmp_path / "run" / CS.SKIPPED).read_text())
    assert record["failures"] == [{"scene": "washer", "pile_seed": C.pile_seed(7, 1),
                                   "failures": ["RuntimeError: solver fault in pile 1"]}]


def test_piles_counts_accepted_piles_and_replaces_rejected_ones(tmp_path, fake_piles):
    behaviour, calls = fake_piles
    behaviour.update({0: "reject", 2: "broken"})
    out = tmp_path / "run"
    stats = C.collect(_cfg(out))
    # 0 rejected, 2 failed every try: both replaced by the next seeds of the stream.
    assert _accepted(out) == sorted(C.pile_seed(7, i) for i in (1, 3, 4))
    assert stats.rejected_seeds == [C.pile_seed(7, 0), C.pile_seed(7, 2)]
    assert calls.count(2) == CJ.PILE_TRIES and not stats.exhausted
    assert "2 rejected pile(s) in all, replaced by later seeds" in stats.summary()
    calls.clear()
    again = C.collect(_cfg(out))  # a rerun neither redoes nor loses anything
    assert calls == [] and again.piles_done == 0 and again.piles_already_done == 3


def test_max_piles_stops_early_and_a_rerun_goes_on(tmp_path, fake_piles):
    _, calls = fake_piles
    out = tmp_path / "run"
    first = C.collect(_cfg(out, max_piles=1))
    assert (first.piles_done, first.stopped_early) == (1, True)
    second = C.collect(_cfg(out, max_piles=5))
    assert (second.piles_done, second.piles_already_done, second.stopped_early) == (2, 1, False)
    assert calls == [0, 1, 2] and _accepted(out) == sorted(C.pile_seed(7, i) for i in range(3))


def test_seed_stream_runs_out_when_every_pile_is_rejected(tmp_path, fake_piles):
    behaviour, _ = fake_piles
    behaviour.update({i: "reject" for i in range(100)})
    stats = C.collect(_cfg(tmp_path / "run", piles=2))
    assert stats.exhausted and len(stats.rejected_seeds) == 2 * C.SEED_STREAM_FACTOR + 16


def test_second_run_into_the_same_folder_fails_with_one_line(tmp_path, fake_piles, capsys):
    out = tmp_path / "run"
    out.mkdir()
    held = CS.lock(out)  # a first run, still going
    try:
        with pytest.raises(C.CollectError, match="another collection is writing into"):
            C.collect(_cfg(out))
        capsys.readouterr()
        code = C.main(["--scene", "washer", "--out", str(out), "--piles", "1",
                       "--num-points", "16", "--no-progress"])
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert code == 2 and len(err) == 1 and "another collection" in err[0]
    finally:
        held.close()
    C.collect(_cfg(out))  # the lock is gone with its holder
    assert len(_accepted(out)) == 3


def test_one_cloud_per_pile_in_a_shard(tmp_path, fake_piles):
    C.collect(_cfg(tmp_path / "run", retrievals_per_pile=5, piles=1))
    d = tmp_path / "run" / "retrieval"
    assert D.read_manifest(d)["version"] == D.DATA_VERSION == 2
    with np.load(d / "shard-00000.npz") as z:
        assert "points" not in z.files
        assert z["clouds"].shape == (1, 16, 3) and z["cloud_index"].tolist() == [0] * 5
    ds = DS.ShardDataset(d, "retrieval", split="all")
    assert ds.arrays["points"].shape == (5, 16, 3) and len(np.unique(ds.cloud_ids)) == 1


def test_version_1_shards_are_still_read(tmp_path):
    """A dataset written before clouds were shared: ``points`` per sample, version 1."""
    from affordance.collect import PileJob

    root = tmp_path / "old"
    job = PileJob(scene="washer", index=0, pile_seed=11, retrievals=3, pick_places=0,
                  garments=None, resolution=None, categories=None, num_points=16)
    samples = _samples(job, 3)
    with D.ShardWriter(root, "retrieval") as w:
        w.extend(samples)
    shard = root / "shard-00000.npz"
    arrays = D.read_shard(shard, "retrieval")  # per-sample points: the version 1 layout
    np.savez(shard, **arrays)
    manifest = json.loads((root / D.MANIFEST).read_text())
    manifest["version"] = 1
    (root / D.MANIFEST).write_text(json.dumps(manifest))
    with np.load(shard) as z:
        assert "points" in z.files and "clouds" not in z.files
    ds = DS.ShardDataset(root, "retrieval", split="all")
    np.testing.assert_array_equal(ds.arrays["points"], np.stack([s.points for s in samples]))
    # Appending to it writes a version 2 shard beside the old one; both read.
    job2 = PileJob(scene="washer", index=1, pile_seed=12, retrievals=2, pick_places=0,
                   garments=None, resolution=None, categories=None, num_points=16)
    with D.ShardWriter(root, "retrieval") as w:
        w.extend(_samples(job2, 2))
    assert D.read_manifest(root)["version"] == 2
    ds = DS.ShardDataset(root, "retrieval", split="all")
    assert sorted(ds.arrays["pile_seed"].tolist()) == [11, 11, 11, 12, 12]
    assert DS.main(["stats", str(root)]) == 0


def test_a_pool_collection_stops_on_ctrl_c_delivered_to_any_thread():
    """Ctrl-C while the parent waits for piles: the kernel may hand SIGINT to one of the
    pool's threads; the parent must still raise KeyboardInterrupt (it went on for minutes
    with a wait that had no timeout). SIGINT is blocked in the main thread here, so it
    lands on another one, as it did."""
    import multiprocessing
    import os
    import signal
    import threading
    import time

    from affordance.collect_backends import as_finished

    # Python's own Ctrl-C handler: a test before this one may have run a pool worker's
    # initialiser in this process, which ignores SIGINT.
    handler = signal.signal(signal.SIGINT, signal.default_int_handler)
    pool = multiprocessing.get_context("spawn").Pool(2)
    timer = threading.Timer(1.0, os.kill, (os.getpid(), signal.SIGINT))
    timer.start()  # before the mask: this thread may take the signal
    start = time.perf_counter()
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        with pytest.raises(KeyboardInterrupt):
            for _ in as_finished(pool, time.sleep, [60.0, 60.0], poll=0.2):
                pass
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        signal.signal(signal.SIGINT, handler)
        timer.cancel()
        pool.terminate()
        pool.join()
    assert time.perf_counter() - start < 10.0
