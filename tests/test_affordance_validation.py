"""Training and `dataset stats` refuse the same bad data, with one line; a non-finite loss
stops training with one line and no checkpoint."""

from __future__ import annotations

import numpy as np
import pytest

import affordance.data as D
import affordance.dataset as DS
import affordance.train as T


def _sample(rng, pile: int, n: int = 64) -> D.RetrievalSample:
    pts = rng.random((n, 3)).astype(np.float32)
    return D.RetrievalSample(points=pts, garment_ids=np.zeros(n, np.int16), categories=("top",),
                             action_point=pts[3], label=pile % 2, scene="washer",
                             pile_seed=pile, action_index=3)


def _dataset(root, corrupt=None):
    rng = np.random.default_rng(0)
    with D.ShardWriter(root, "retrieval", shard_size=8) as w:
        for pile in range(8):
            w.add(_sample(rng, pile))
    if corrupt is not None:  # rewrite the shard as a buggy writer would have
        shard = root / "shard-00000.npz"
        with np.load(shard) as z:
            arrays = {k: z[k] for k in z.files}
        corrupt(arrays)
        np.savez(shard, **arrays)
    return root


def _nan_points(a):
    a["clouds"][2, 5, 1] = np.nan  # the cloud of sample 2 (one per pile here)


def _bad_label(a):
    a["label"][3] = 7


def _bad_index(a):
    a["action_index"][1] = 10_000


def _run(main, argv, capsys):
    capsys.readouterr()
    code = main(argv)
    return code, [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]


@pytest.mark.parametrize("corrupt, message", [
    (_nan_points, "non-finite points"),
    (_bad_label, "labels must be 0, 1 or 255"),
    (_bad_index, "action_index out of range"),
])  # fmt: skip
def test_train_and_stats_refuse_the_same_shard(tmp_path, capsys, monkeypatch, corrupt, message):
    root = _dataset(tmp_path / "ds", corrupt)
    monkeypatch.setattr(T, "fit", lambda *a, **k: pytest.fail("trained on bad data"))
    train_args = ["--module", "retrieval", "--data", str(root), "--out", str(tmp_path / "run"),
                  "--model-size", "tiny", "--no-progress"]
    for main, argv in ((T.main, train_args), (DS.main, ["stats", str(root)])):
        code, err = _run(main, argv, capsys)
        assert code == 2 and len(err) == 1 and message in err[0], err
    assert not (tmp_path / "run" / "last.pt").exists()


def test_clean_shard_passes_both(tmp_path, capsys):
    root = _dataset(tmp_path / "ds")
    assert DS.main(["stats", str(root)]) == 0
    D.check_samples(DS.ShardDataset(root, "retrieval", split="all").arrays, str(root))


def test_array_data_refuses_nan_and_bad_labels():
    pts = np.zeros((2, 16, 3), np.float32)
    ok = dict(labels=np.array([0, 1]), index=np.array([0, 1]))
    T.ArrayData(points=pts, **ok)
    bad = pts.copy()
    bad[1, 0, 0] = np.inf
    with pytest.raises(D.DataError, match="non-finite points"):
        T.ArrayData(points=bad, **ok)
    with pytest.raises(D.DataError, match="labels must be 0 or 1"):
        T.ArrayData(points=pts, labels=np.array([0, 2]), index=np.array([0, 1]))


def test_non_finite_loss_stops_with_one_line_and_no_checkpoint(tmp_path, capsys, monkeypatch):
    root = _dataset(tmp_path / "ds")
    real = T._batch_logits

    def diverging(model, batch, device, **kw):
        logit, label = real(model, batch, device, **kw)
        return logit * float("nan"), label

    monkeypatch.setattr(T, "_batch_logits", diverging)
    out = tmp_path / "run"
    code, err = _run(T.main, ["--module", "retrieval", "--data", str(root), "--out", str(out),
                              "--model-size", "tiny", "--epochs", "1", "--batch-size", "4",
                              "--no-progress"], capsys)
    assert code != 0 and len(err) == 1 and "non-finite loss" in err[0], err
    assert not (out / "last.pt").exists() and not (out / "best.pt").exists()
