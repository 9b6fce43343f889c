"""Tests of the learning half: PointNet++ ops, affordance modules, checkpoints, data, training.

All on tiny networks and clouds, so the whole file runs in well under a minute on a CPU.
"""

from __future__ import annotations

import csv
import dataclasses
import json
import math

import numpy as np
import pytest
import torch

from affordance import data as D
from affordance import dataset as DS
from affordance import pointnet2 as P
from affordance import train as T
from affordance.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from affordance.modules import (
    PAPER_HIGH_THRESHOLD,
    HighThreshold,
    MarginRule,
    ModuleKind,
    PlaceAffordance,
    PlaceConfig,
    RetrievalAffordance,
    RetrievalNetConfig,
    build_model,
    calibrate_high_threshold,
    config_class,
)


@pytest.fixture(autouse=True, scope="module")
def _one_thread():
    # The tiny nets are overhead-bound, and on a shared 2-core machine a second OpenMP thread
    # that gets descheduled stalls every parallel region (10-20x slower steps).
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _cloud(rng, n, lo=(0.0, 0.0, 0.0), hi=(0.5, 0.5, 0.3)):
    return rng.uniform(lo, hi, size=(n, 3)).astype(np.float32)


# --------------------------------------------------------------------------- references


def _fps_ref(x: np.ndarray, n: int, start: int) -> list[int]:
    x = x.astype(np.float64)
    dist = np.full(len(x), np.inf)
    out, far = [], start
    for _ in range(n):
        out.append(far)
        dist = np.minimum(dist, ((x - x[far]) ** 2).sum(1))
        far = int(np.argmax(dist))
    return out


def _ball_ref(x: np.ndarray, c: np.ndarray, r: float, k: int) -> np.ndarray:
    out = np.zeros((len(c), k), dtype=np.int64)
    for s, centre in enumerate(c.astype(np.float64)):
        found = [j for j, p in enumerate(x.astype(np.float64)) if ((p - centre) ** 2).sum() < r * r]
        found = found[:k]
        out[s] = found + [found[0]] * (k - len(found)) if found else 0
    return out


# --------------------------------------------------------------------------- PointNet++ ops


def test_fps_matches_bruteforce_both_paths(rng):
    x = np.stack([_cloud(rng, 300) for _ in range(6)])
    starts = torch.tensor([0, 5, 17, 299, 3, 100])
    # B = 6 takes the batched torch loop, B = 1 the numpy loop: both must equal the reference.
    batched = P.farthest_point_sample(torch.from_numpy(x), 40, starts)
    for b in range(6):
        ref = _fps_ref(x[b], 40, int(starts[b]))
        assert batched[b].tolist() == ref
        single = P.farthest_point_sample(torch.from_numpy(x[b:b + 1]), 40, int(starts[b]))
        assert single[0].tolist() == ref
    assert len(set(batched[0].tolist())) == 40  # no point sampled twice
    with pytest.raises(ValueError):
        P.farthest_point_sample(torch.from_numpy(x), 301)


def test_ball_query_matches_bruteforce(rng):
    x = _cloud(rng, 400)
    c = x[rng.choice(400, 30, replace=False)]
    d2 = ((c[:, None].astype(np.float64) - x[None]) ** 2).sum(-1)
    for r, k in ((0.08, 8), (0.15, 64), (0.03, 5)):
        # Radii that no distance comes within 1e-6 m^2 of, so float32 rounding cannot flip one.
        assert np.abs(d2 - r * r).min() > 1e-6
        got = P.ball_query(torch.from_numpy(x)[None], torch.from_numpy(c)[None], r, k)[0]
        ref = _ball_ref(x, c, r, k)
        np.testing.assert_array_equal(got.numpy(), ref)
    # More neighbours wanted than points exist: padded with the first one found.
    small = torch.from_numpy(x[:10])[None]
    got = P.ball_query(small, small[:, :2], 10.0, 16)[0]
    assert got[0].tolist() == list(range(10)) + [0] * 6


def test_three_nn_interpolation_matches_bruteforce(rng):
    fine, coarse = _cloud(rng, 50), _cloud(rng, 12)
    feats = rng.normal(size=(12, 4)).astype(np.float32)
    got = P.three_nn_interpolate(*(torch.from_numpy(a)[None] for a in (fine, coarse, feats)))[0]
    for i, p in enumerate(fine):
        d2 = ((coarse - p) ** 2).sum(1)
        nn3 = np.argsort(d2)[:3]
        w = 1.0 / (d2[nn3] + 1e-8)
        np.testing.assert_allclose(got[i].numpy(), (w[:, None] * feats[nn3]).sum(0) / w.sum(),
                                   rtol=1e-4, atol=1e-5)


def test_set_abstraction_equals_naive_grouping(rng):
    """The first-layer-per-point rewrite must give the naive grouped MLP's numbers."""
    torch.manual_seed(0)
    cfg = P.SAConfig(16, 0.2, 8, (8, 12))
    sa = P.SetAbstraction(cfg, in_feats=3, fps_start=0, eps=1e-5)
    for bn in sa.mlp.norms:  # non-trivial running stats for the eval check
        bn.running_mean.uniform_(-0.5, 0.5)
        bn.running_var.uniform_(0.5, 2.0)
        bn.weight.data.uniform_(0.5, 1.5)
        bn.bias.data.uniform_(-0.2, 0.2)
    xyz = torch.from_numpy(np.stack([_cloud(rng, 100), _cloud(rng, 100)]))
    for training in (True, False):
        sa.train(training)
        centres, got = sa(xyz, xyz)
        idx = P.ball_query(xyz, centres, cfg.radius, cfg.nsample)
        g = torch.cat([P.index_points(xyz, idx) - centres[:, :, None], P.index_points(xyz, idx)],
                      -1)
        h = g
        for lin, bn in zip(sa.mlp.linears, sa.mlp.norms):
            h = torch.relu(bn(lin(h).reshape(-1, lin.out_features)).reshape(*h.shape[:-1], -1))
        torch.testing.assert_close(got, h.amax(2), rtol=1e-4, atol=1e-5)


def test_pointnet2_shapes():
    torch.manual_seed(0)
    net = P.PointNet2().eval()  # the paper's sizes
    with torch.inference_mode():
        out = net(torch.rand(1, 1024, 3))
    assert out.shape == (1, 1024, 128)
    tiny = P.PointNet2(P.PointNet2Config.tiny())
    out = tiny(torch.rand(2, 100, 3))
    assert out.shape == (2, 100, tiny.feature_dim) and torch.isfinite(out).all()
    with pytest.raises(ValueError, match="at least"):
        tiny(torch.rand(1, 10, 3))
    assert P.PointNet2Config.from_dict(P.PointNet2Config().to_dict()) == P.PointNet2Config()
    with pytest.raises(ValueError):
        P.PointNet2Config(fp_mlps=((8,),))


def test_permutation_equivariance(rng):
    """What is exact and what is not.

    FPS depends on the order of the cloud only through its start point, and ball query only
    when a ball holds more than ``nsample`` points ("the first k" are then different points).
    So with the start point kept in place and balls that never truncate, permuting the input
    permutes the features exactly (eval mode; train-mode BN statistics also count the padding
    copies, which depend on order). With truncating balls it is only approximate.
    """
    cfg = P.PointNet2Config(
        sa=(P.SAConfig(24, 0.2, 96, (8, 16)), P.SAConfig(8, 0.4, 24, (16, 16))),
        global_mlp=(16, 32), fp_mlps=((16,), (16,), (16, 16)),
    )
    torch.manual_seed(1)
    net = P.PointNet2(cfg).eval()
    x = torch.from_numpy(_cloud(rng, 96))[None]
    perm = torch.from_numpy(np.r_[0, 1 + rng.permutation(95)])  # keeps the FPS start point
    fps, fps_p = (P.farthest_point_sample(a, 24) for a in (x, x[:, perm]))
    assert torch.equal(perm[fps_p], fps)
    with torch.no_grad():
        out, out_p = net(x), net(x[:, perm])
    torch.testing.assert_close(out_p, out[:, perm], rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- modules


def _highest_points_set(rng, clouds=24, per_cloud=6, n=96):
    """Clouds, action indices and labels where "the highest points succeed": label = z of the
    action point above the cloud's median z."""
    pts = np.stack([_cloud(rng, n) for _ in range(clouds)])
    idx = np.stack([rng.choice(n, per_cloud, replace=False) for _ in range(clouds)])
    z = np.take_along_axis(pts[:, :, 2], idx, 1)
    lab = (z > np.median(pts[:, :, 2], axis=1, keepdims=True)).astype(np.float32)
    return pts, idx, lab


def test_retrieval_overfits_highest_points(rng):
    torch.manual_seed(0)
    cfg = RetrievalNetConfig(encoder=P.PointNet2Config.tiny(), hidden=32, dropout=0.0)
    model = RetrievalAffordance(cfg)
    pts, idx, lab = (torch.from_numpy(a) for a in _highest_points_set(rng))
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    for _ in range(200):
        # Several supervised points per cloud: one forward pass serves them all.
        logit = model.logits(pts).gather(1, idx)
        loss = torch.nn.functional.binary_cross_entropy_with_logits(logit, lab)
        opt.zero_grad()
        loss.backward()
        opt.step()
        if loss.item() < 0.05:
            break
    # BN running averages trail the weights after this few steps; recompute them exactly
    # (a cumulative average over the data) so eval mode sees what training saw.
    for m in model.modules():
        if isinstance(m, torch.nn.BatchNorm1d):
            m.reset_running_stats()
            m.momentum = None
    with torch.no_grad():
        model(pts)
        model.eval()
        scores = model(pts).gather(1, idx)
    acc = ((scores > 0.5).float() == lab).float().mean().item()
    assert acc > 0.95, (acc, loss.item())


def test_place_forward_and_gradients(rng):
    torch.manual_seed(0)
    model = PlaceAffordance(PlaceConfig.tiny())
    pts = torch.from_numpy(np.stack([_cloud(rng, 80) for _ in range(3)])).requires_grad_()
    pick = torch.tensor([3, 40, 79])
    out = model(pts, pick)
    assert out.shape == (3, 80) and ((out >= 0) & (out <= 1)).all()
    # A 3-D pick point is snapped to its nearest cloud point.
    near = pts.detach()[torch.arange(3), pick] + 1e-4
    torch.testing.assert_close(model.eval()(pts, near), model(pts, pick))
    model.train()
    model(pts, pick).sum().backward()
    assert pts.grad is not None and pts.grad.abs().sum() > 0
    for enc in (model.pick_encoder, model.place_encoder):
        assert sum(p.grad.abs().sum() for p in enc.parameters() if p.grad is not None) > 0
    with pytest.raises(ValueError, match="pick"):
        model(pts)
    with pytest.raises(ValueError, match="valid: retrieval, pick, place"):
        build_model("grasp")


def test_margin_rule():
    rule = MarginRule()
    before = torch.tensor([0.0, 0.2, 0.45, 0.3])
    after = torch.tensor([0.05, 0.35, 0.52, 0.25])
    assert rule.label(before, after).tolist() == [False, True, True, False]


# --------------------------------------------------------------------------- checkpoints


def test_checkpoint_roundtrip_and_errors(tmp_path, rng):
    torch.manual_seed(0)
    cfg = RetrievalNetConfig.tiny()
    model = RetrievalAffordance(cfg)
    model.train()
    model(torch.rand(4, 80, 3))  # move the BN running stats off their defaults
    model.eval()
    x = torch.from_numpy(_cloud(rng, 80))[None]
    path = save_checkpoint(tmp_path / "m.pt", model, cfg, step=7, epoch=2,
                           data_summary={"n": np.int64(5)}, metrics={"auroc": 0.9})
    loaded, meta = load_checkpoint(path, kind="retrieval", config=cfg)
    with torch.no_grad():
        torch.testing.assert_close(loaded(x), model(x))
    assert (meta.step, meta.epoch, meta.kind, meta.data_summary["n"]) == (7, 2,
                                                                          ModuleKind.RETRIEVAL, 5)

    def fails(p, match, **kw):
        with pytest.raises(CheckpointError, match=match) as e:
            load_checkpoint(p, **kw)
        assert "\n" not in str(e.value) and str(p) in str(e.value)

    fails(path, "expected pick", kind="pick")
    fails(path, "config mismatch", config=RetrievalNetConfig.tiny().__class__(
        encoder=P.PointNet2Config.tiny(), hidden=16))
    corrupt = tmp_path / "corrupt.pt"
    corrupt.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    fails(corrupt, "not a readable checkpoint")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"\x00garbage" * 10)
    fails(junk, "not a readable checkpoint")
    other = tmp_path / "other.pt"
    torch.save({"weights": torch.zeros(3)}, other)
    fails(other, "not a taichi-garment-affordance checkpoint")
    fails(tmp_path / "missing.pt", "no such")
    # Weights that do not fit their stored config (a tampered or mixed-up file).
    ck = torch.load(path, weights_only=True)
    ck["config"]["hidden"] = 8
    torch.save(ck, other)
    fails(other, "weights do not fit")


# --------------------------------------------------------------------------- data


def _retrieval_sample(rng, pile, scene="washer", n=96):
    pts = _cloud(rng, n)
    gid = rng.integers(0, 2, n).astype(np.int16)
    i = int(rng.integers(n))
    return D.RetrievalSample(pts, gid, ["tshirt", "trousers"], pts[i] + 1e-4,
                             int(pts[i, 2] > np.median(pts[:, 2])), scene, pile,
                             "" if pts[i, 2] > 0.15 else "floor")


def _adaptation_sample(rng, pile, n=96):
    pts = _cloud(rng, n)
    i, j = rng.choice(n, 2, replace=False)
    return D.AdaptationSample(pts, np.zeros(n, np.int16), ["skirt"], pts[i], pts[j],
                              pts + 0.01, "sofa", pile)


def test_choice_headroom_compares_the_best_tried_garment_with_all_tried(tmp_path, rng, capsys):
    """Per cloud with two garments tried: garment 0 always retrieved, garment 1 never:
    0.5 over all tried, 1.0 for the best garment; a cloud with one garment tried is not
    counted, and a pile's full cloud is the one showing the most garments."""
    root = tmp_path / "ds"
    n = 96
    with D.ShardWriter(root, "retrieval") as w:
        for pile in range(3):
            full = _cloud(rng, n)
            gid = (np.arange(n) % 3).astype(np.int16)  # 3 garments shown
            for i in (0, 3, 1, 4):  # points on garments 0, 0, 1, 1
                w.add(D.RetrievalSample(full, gid, ["tshirt", "trousers", "hat"], full[i],
                                        int(gid[i] == 0), "sofa", pile,
                                        "" if gid[i] == 0 else "others_dragged_out"))
            later = _cloud(rng, n)  # 2 garments shown, only garment 1 tried
            gid2 = (np.arange(n) % 2 + 1).astype(np.int16)
            w.add(D.RetrievalSample(later, gid2, ["tshirt", "trousers", "hat"], later[0],
                                    0, "sofa", pile, "others_dragged_out"))
    h = DS.dataset_stats(root)["scenes"]["sofa"]["choice_headroom"]
    assert h["all"] == {"clouds": 3, "tried_success": 0.5, "best_garment_success": 1.0}
    assert h["full"] == h["all"]
    assert DS.main(["stats", str(root)]) == 0
    assert "3 full piles' clouds with 2+ garments tried: success 0.500 over all tried, " \
        "1.000 for the best tried garment" in capsys.readouterr().out


def test_shard_writer_resume(tmp_path, rng):
    root = tmp_path / "ds"
    w = D.ShardWriter(root, D.SampleKind.RETRIEVAL, shard_size=4)
    for pile in range(10):  # 8 flushed in 2 shards, 2 buffered
        w.add(_retrieval_sample(rng, pile))
    assert w.num_samples == 8 and w.num_buffered == 2
    # "Crash": the writer vanishes unflushed, mid-way through writing shard 2 and its manifest.
    del w
    (root / "shard-00002.npz").write_bytes(b"half a shard")
    (root / ".manifest.json.123.tmp").write_text("{")
    w = D.ShardWriter(root, "retrieval", shard_size=4)
    assert w.num_samples == 8
    done = w.completed_piles()
    assert done == {("washer", p) for p in range(8)}
    for pile in range(14):  # the collector redoes what is not on disk
        if ("washer", pile) not in done:
            w.add(_retrieval_sample(rng, pile))
    w.close()
    m = D.read_manifest(root)
    assert m["num_samples"] == 14 and [s["file"] for s in m["shards"]] == [
        f"shard-{i:05d}.npz" for i in range(4)]
    assert not list(root.glob(".*.tmp"))
    ds = DS.ShardDataset(root, "retrieval", split="all")
    assert sorted(ds.arrays["pile_seed"].tolist()) == list(range(14))  # none lost, none twice
    assert ds.arrays["points"].shape == (14, 96, 3)
    with pytest.raises(D.DataError, match="retrieval samples"):
        D.ShardWriter(root, "adaptation")


def test_dataset_split_by_pile_and_stats(tmp_path, rng, capsys):
    root = tmp_path / "ds"
    with D.ShardWriter(root, "retrieval", shard_size=16) as w:
        for pile in range(30):
            for _ in range(3):
                w.add(_retrieval_sample(rng, pile, scene="sofa" if pile % 3 else "basket"))
    tr = DS.ShardDataset(root, ModuleKind.RETRIEVAL, "train", val_fraction=0.3, seed=1)
    va = DS.ShardDataset(root, ModuleKind.RETRIEVAL, "val", val_fraction=0.3, seed=1)
    piles = lambda ds: set(zip(ds.arrays["scene"].tolist(), ds.arrays["pile_seed"].tolist()))  # noqa: E731
    assert len(tr) + len(va) == 90 and len(va) > 0
    assert not piles(tr) & piles(va)
    item = tr[0]
    assert item["points"].shape == (96, 3) and item["index"].dtype == torch.int64
    only = DS.ShardDataset(root, "retrieval", "all", scene="basket")
    assert set(only.arrays["scene"].tolist()) == {"basket"}
    with pytest.raises(D.DataError, match="no samples of scene"):
        DS.ShardDataset(root, "retrieval", scene="washer")
    with pytest.raises(D.DataError, match="adaptation samples needed"):
        DS.ShardDataset(root, "place")
    assert DS.main(["stats", str(root)]) == 0
    out = capsys.readouterr().out
    assert "90 retrieval samples" in out and "tshirt" in out and "basket" in out
    # A collector's output: a retrieval and an adaptation dataset side by side.
    with D.ShardWriter(tmp_path / "run" / "adaptation", "adaptation") as w:
        w.add(_adaptation_sample(rng, 0))
    with D.ShardWriter(tmp_path / "run" / "retrieval", "retrieval") as w:
        w.add(_retrieval_sample(rng, 0))
    capsys.readouterr()
    assert DS.main(["stats", str(tmp_path / "run")]) == 0
    out = capsys.readouterr().out
    assert "1 adaptation samples" in out and "1 retrieval samples" in out
    assert DS.main(["stats", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no such dataset directory" in err


def test_samples_of_one_cloud_share_a_forward_pass(tmp_path, rng):
    root = tmp_path / "ds"
    with D.ShardWriter(root, "retrieval", shard_size=64) as w:
        for pile in range(6):
            pts = _cloud(rng, 96)
            for k in range(4):  # four labelled grasps of one observed pile
                w.add(D.RetrievalSample(pts, np.zeros(96, np.int16), ["tshirt"], pts[k * 7],
                                        k % 2, "sofa", pile))
    ds = DS.ShardDataset(root, "retrieval", "all")
    ids = ds.cloud_ids
    assert len(np.unique(ids)) == 6
    assert all(len(np.unique(ds.arrays["pile_seed"][ids == c])) == 1 for c in np.unique(ids))
    batches = DS.cloud_batches(ids, 10, torch.Generator().manual_seed(0))
    flat = sorted(i for b in batches for i in b)
    assert flat == list(range(len(ds)))  # every sample once
    for b in batches:  # no cloud split across batches
        for c in np.unique(ids[b]):
            assert set(np.flatnonzero(ids == c)) <= set(b)
    model = build_model("retrieval", RetrievalNetConfig.tiny()).eval()
    batch = torch.utils.data.default_collate([ds[i] for i in batches[0]])
    with torch.no_grad():
        grouped, label = T._batch_logits(model, batch, torch.device("cpu"))
        plain = model.logits(batch["points"]).gather(1, batch["index"].view(-1, 1)).squeeze(1)
    torch.testing.assert_close(grouped, plain, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(label, batch["label"])

    # The place module is conditioned on each sample's pick: its encoders still run once
    # per cloud, its head once per sample.
    root = tmp_path / "ad"
    with D.ShardWriter(root, "adaptation", shard_size=64) as w:
        for pile in range(3):
            pts = _cloud(rng, 96)
            for k in range(3):
                w.add(D.AdaptationSample(pts, np.zeros(96, np.int16), ["skirt"], pts[k],
                                         pts[40 + k], pts + 0.01, "sofa", pile, label=k % 2))
    ads = DS.ShardDataset(root, "place", "all")
    assert len(np.unique(ads.cloud_ids)) == 3
    place = build_model("place", PlaceConfig.tiny()).eval()
    batch = torch.utils.data.default_collate([ads[i] for i in range(len(ads))])
    with torch.no_grad():
        grouped, _ = T._batch_logits(place, batch, torch.device("cpu"))
        plain = place.logits(batch["points"], batch["pick_index"]).gather(
            1, batch["index"].view(-1, 1)).squeeze(1)
    torch.testing.assert_close(grouped, plain, rtol=1e-5, atol=1e-5)


def test_a_label_spreads_to_the_near_points_of_its_own_garment_only(tmp_path, rng):
    # A line of points 1 cm apart, garments alternating in blocks of 4: a grasp at point 10
    # (garment 0, block 8-11) spreads within 2.5 cm to 8, 9 and 11; 12 is as near but
    # garment 1's.
    n = 96  # the tiny encoder wants 64 or more
    pts = np.zeros((n, 3), np.float32)
    pts[:, 0] = 0.01 * np.arange(n)
    gid = ((np.arange(n) // 4) % 2).astype(np.int16)
    root = tmp_path / "ds"
    with D.ShardWriter(root, "retrieval", shard_size=64) as w:
        for pile, (a, unknown) in enumerate([(10, False), (10, True)]):
            g = gid.copy()
            if unknown:
                g[a] = -1
            w.add(D.RetrievalSample(pts, g, ["tshirt", "scarf"], pts[a], 1, "sofa", pile))
    plain = DS.ShardDataset(root, "retrieval", "all")
    assert "spread_index" not in plain[0]
    with pytest.raises(ValueError, match="label_radius"):
        DS.ShardDataset(root, "retrieval", "all", label_radius=float("nan"))
    with pytest.raises(ValueError, match="label radius"):
        T.TrainConfig(label_radius=-0.01)
    ds = DS.ShardDataset(root, "retrieval", "all", label_radius=0.025)
    item = ds[0]
    spread = item["spread_index"][item["spread_weight"] > 0].tolist()
    assert spread[0] == 10 and sorted(spread) == [8, 9, 10, 11]
    assert item["spread_index"].shape == (DS.SPREAD_POINTS,)
    # A point of no known garment spreads to nothing.
    assert ds[1]["spread_index"][ds[1]["spread_weight"] > 0].tolist() == [10]

    # The loss weighs each sample once, whatever its spread: all-equal logits per sample
    # give the one-point loss.
    logit = torch.tensor([[0.3] * 4 + [5.0] * 12, [-1.0] + [7.0] * 15])
    weight = torch.tensor([[1.0] * 4 + [0.0] * 12, [1.0] + [0.0] * 15])
    label = torch.tensor([1.0, 0.0])
    torch.testing.assert_close(T._loss(logit, label, weight),
                               T._loss(torch.tensor([0.3, -1.0]), label, None))
    batch = torch.utils.data.default_collate([ds[0], ds[1]])
    model = build_model("retrieval", RetrievalNetConfig.tiny()).eval()
    with torch.no_grad():
        spread_logits, _ = T._batch_logits(model, batch, torch.device("cpu"), spread=True)
        one, _ = T._batch_logits(model, batch, torch.device("cpu"))
    assert spread_logits.shape == (2, DS.SPREAD_POINTS)
    torch.testing.assert_close(spread_logits[:, 0], one)


# --------------------------------------------------------------------------- training


def test_auroc_matches_pairwise(rng):
    s = rng.integers(0, 5, 60).astype(float)  # many ties
    y = rng.integers(0, 2, 60)
    pos, neg = s[y == 1], s[y == 0]
    pair = ((pos[:, None] > neg[None]) + 0.5 * (pos[:, None] == neg[None])).mean()
    assert math.isclose(T.auroc(s, y), pair)
    assert math.isnan(T.auroc(s, np.ones(60)))
    m = T.binary_metrics(np.array([0.9, 0.8, 0.2, 0.6]), np.array([1, 0, 0, 1]))
    assert (m["accuracy"], m["precision"], m["recall"]) == (0.75, 2 / 3, 1.0)


def test_reliability_bins_scores_and_weighs_the_calibration_error():
    scores = np.array([0.05, 0.15, 0.12, 0.95, 1.0, 0.91])
    labels = np.array([0, 1, 0, 1, 1, 0])
    curve = T.reliability(scores, labels, bins=10)
    counts = [b["count"] for b in curve["bins"]]
    assert counts == [1, 2, 0, 0, 0, 0, 0, 0, 0, 3]  # a score of 1.0 goes in the last bin
    assert curve["bins"][1]["success_rate"] == 0.5
    assert curve["bins"][1]["mean_score"] == pytest.approx(0.135)
    assert curve["bins"][2]["success_rate"] is None
    want = (1 * 0.05 + 2 * abs(0.5 - 0.135) + 3 * abs(2 / 3 - (0.95 + 1.0 + 0.91) / 3)) / 6
    assert curve["ece"] == pytest.approx(want)
    perfect = T.reliability(np.array([0.0, 0.0, 1.0]), np.array([0, 0, 1]))
    assert perfect["ece"] == pytest.approx(0.0)
    assert math.isnan(T.reliability(np.zeros(0), np.zeros(0))["ece"])


def test_choice_success_compares_each_clouds_best_scored_action_with_its_mean():
    # cloud 0: the best-scored action fails (mean 2/3); cloud 1: a success and a failure tie
    # at the top (0.5; mean 2/3); cloud 2: one label only, left out.
    scores = np.array([0.9, 0.2, 0.1, 0.7, 0.7, 0.1, 0.99])
    labels = np.array([0, 1, 1, 1, 0, 1, 1])
    clouds = np.array([0, 0, 0, 1, 1, 1, 2])
    got = T.choice_success(scores, labels, clouds)
    assert got["choice_clouds"] == 2
    assert got["chosen_success"] == pytest.approx((0.0 + 0.5) / 2)
    assert got["tried_success"] == pytest.approx((2 / 3 + 2 / 3) / 2)
    flipped = T.choice_success(1.0 - scores, labels, clouds)
    assert flipped["chosen_success"] == pytest.approx((1.0 + 1.0) / 2)
    assert math.isnan(T.choice_success(scores[-1:], labels[-1:], clouds[-1:])["chosen_success"])


def test_train_cli_epoch_resume_and_errors(tmp_path, rng, capsys):
    root = tmp_path / "ds"
    with D.ShardWriter(root, "retrieval", shard_size=8) as w:
        for pile in range(8):
            for _ in range(2):
                w.add(_retrieval_sample(rng, pile))
    out = tmp_path / "run"
    args = ["--module", "retrieval", "--data", str(root), "--out", str(out), "--batch-size", "8",
            "--model-size", "tiny", "--val-fraction", "0.25", "--no-progress"]
    assert T.main(args + ["--epochs", "1"]) == 0
    for f in ("last.pt", "best.pt", "metrics.csv", "curve.png", "calibration.png"):
        assert (out / f).stat().st_size > 0
    assert (out / "curve.png").read_bytes()[:4] == b"\x89PNG"
    cal = json.loads((out / "calibration.json").read_text())
    assert cal["epoch"] == 1 and sum(b["count"] for b in cal["bins"]) == cal["num_samples"] > 0
    assert T.main(args + ["--epochs", "2", "--resume"]) == 0
    rows = list(csv.DictReader((out / "metrics.csv").open()))
    assert [r["epoch"] for r in rows] == ["1", "2"] and "val_chosen_success" in rows[0]
    assert int(rows[1]["step"]) == 2 * int(rows[0]["step"])
    _, meta = load_checkpoint(out / "last.pt")
    assert meta.epoch == 2 and meta.optimizer_state is not None
    assert meta.extra["train_config"]["module"] == "retrieval"
    capsys.readouterr()
    assert T.main(args + ["--epochs", "3"]) == 2  # would overwrite last.pt without --resume
    assert T.main(args[:3] + [str(tmp_path / "missing")] + args[4:]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "--resume" in err[0] and "no such dataset directory" in err[1]
    json.loads(json.dumps(meta.data_summary))  # plain data


def test_train_pick_place_with_margin_labels(tmp_path, rng):
    torch.manual_seed(0)
    ret_cfg = RetrievalNetConfig.tiny()
    ret = save_checkpoint(tmp_path / "ret.pt", RetrievalAffordance(ret_cfg).eval(), ret_cfg,
                          step=0, epoch=0)
    root = tmp_path / "adapt"  # first pass: random places
    with D.ShardWriter(root, "adaptation", shard_size=8) as w:
        for pile in range(6):
            w.add(_adaptation_sample(rng, pile))
    picks = tmp_path / "pick"  # second pass: the place module's best place
    with D.ShardWriter(picks, "adaptation", shard_size=8,
                       meta={"place_source": "place_module"}) as w:
        for pile in range(6):
            w.add(_adaptation_sample(rng, pile))
    assert D.place_sources(root) == {D.PlaceSource.RANDOM}
    assert D.place_sources(picks) == {D.PlaceSource.PLACE_MODULE}
    with pytest.raises(D.DataError, match="unlabelled"):
        DS.ShardDataset(root, "pick")

    def cfg(kind, data, **kw):
        return T.TrainConfig(module=kind, data=str(data), out=str(tmp_path / kind.value),
                             epochs=1, batch_size=4, model_size="tiny", val_fraction=0.3,
                             retrieval_checkpoint=str(ret), progress=False, **kw)

    # The paper's pick label needs the second pass; random-place gains only when asked for.
    with pytest.raises(T.TrainError, match="--random-place-pick"):
        T.train(cfg(ModuleKind.PICK, root))
    for kind, data in ((ModuleKind.PICK, picks), (ModuleKind.PLACE, root)):
        res = T.train(cfg(kind, data))
        assert res.epoch == 1 and res.last_checkpoint.is_file()
        assert isinstance(res.model, build_model(kind, config_class(kind).tiny()).__class__)
    res = T.train(dataclasses.replace(cfg(ModuleKind.PICK, root, random_place_pick=True),
                                      out=str(tmp_path / "random-pick")))
    assert res.epoch == 1
    # The in-memory path, as an online stage would use it.
    pts = np.stack([_cloud(rng, 96) for _ in range(6)])
    arr = T.ArrayData(pts, np.array([0, 1] * 3), np.arange(6), np.arange(6) + 10)
    res = T.train_arrays(T.TrainConfig(module="place", out=str(tmp_path / "mem"), epochs=1,
                                       batch_size=3, model_size="tiny", progress=False), arr, arr)
    assert len(res.history) == 1 and math.isfinite(res.history[0]["val_loss"])


# --------------------------------------------------------------------------- P_high


def test_high_threshold_is_the_lowest_with_the_asked_precision():
    # Successes above 0.55, one failure at 0.5 and failures below: 0.9 precision holds
    # from the 0.55 sample up; including 0.5 gives 5/6 < 0.9.
    scores = [0.1, 0.2, 0.3, 0.5, 0.55, 0.6, 0.7, 0.8, 0.85]
    labels = [0, 0, 0, 0, 1, 1, 1, 1, 1]
    cal = calibrate_high_threshold(scores, labels, precision=0.9, min_support=3)
    assert cal.threshold == pytest.approx(0.525) and cal.achieved == 1.0 and cal.support == 5
    # Too few samples above any qualifying threshold: none (the policy falls back to 0.9).
    none = calibrate_high_threshold(scores, labels, min_support=6)
    assert none.threshold is None and none.high_threshold == PAPER_HIGH_THRESHOLD
    # A model whose scores never reach 0.9 still gets a usable threshold.
    low = calibrate_high_threshold(np.array(scores) * 0.5, labels, min_support=3)
    assert low.threshold == pytest.approx(0.2625)
    assert HighThreshold.from_dict(cal.to_dict()) == cal


def test_retrieval_training_stores_a_calibrated_threshold(tmp_path, rng):
    root = tmp_path / "ret"
    with D.ShardWriter(root, "retrieval", shard_size=64) as w:
        for pile in range(8):
            for _ in range(8):
                w.add(_retrieval_sample(rng, pile))
    cfg = T.TrainConfig(module="retrieval", data=str(root), out=str(tmp_path / "run"),
                        epochs=1, batch_size=16, model_size="tiny", val_fraction=0.4,
                        progress=False)
    res = T.train(cfg)
    val = DS.ShardDataset(root, "retrieval", split="val", val_fraction=0.4)
    scores, labels, _ = T.held_out_scores(res.model, val, 16, torch.device("cpu"))
    want = calibrate_high_threshold(scores, labels)
    for path in (res.best_checkpoint, res.last_checkpoint):
        model, meta = load_checkpoint(path)
        assert meta.calibration == want and model.calibration == want
    # The margin rule follows the calibration unless the paper's threshold is asked for.
    model.calibration = HighThreshold(0.4, 0.9, 1.0, 5, 20)
    assert T.margin_rule_for(cfg, model).high_threshold == 0.4
    paper = dataclasses.replace(cfg, paper_threshold=True)
    assert T.margin_rule_for(paper, model).high_threshold == PAPER_HIGH_THRESHOLD


def test_failed_adaptation_is_labelled_zero(tmp_path, rng):
    # A retrieval model that scores every point 1: P_high after = 1 > 0.5, so the margin
    # rule says 1 for every sample; the judge's failures must still be 0.
    class Confident(RetrievalAffordance):
        def forward(self, points, pick=None):
            return torch.ones(points.shape[:2])

    root = tmp_path / "adapt"
    with D.ShardWriter(root, "adaptation", shard_size=8) as w:
        for pile, reason in enumerate(("", "adaptation_out_of_pile", "nothing_grasped",
                                       "adaptation_dragged_out")):
            s = _adaptation_sample(rng, pile)
            w.add(dataclasses.replace(s, reason=reason))
    ds = DS.ShardDataset(root, "place", split="all", require_labels=False)
    T.label_adaptation(ds, Confident(RetrievalNetConfig.tiny()), MarginRule())
    assert ds.arrays["label"].tolist() == [1, 0, 1, 0]
