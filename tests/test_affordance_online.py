"""Online stage: policy failures feed a hard-example buffer mixed into training batches."""

import numpy as np
import pytest
import torch

from affordance.checkpoint import load_checkpoint, save_checkpoint
from affordance.modules import ModuleKind, RetrievalNetConfig, build_model
from affordance.online import HardBuffer, OnlineConfig, online_train


def test_hard_buffer_keeps_the_most_recent():
    buf = HardBuffer(3)
    for k in range(5):
        buf.add(np.full((4, 3), k, np.float32), k, 0.0)
    assert len(buf) == 3 and [it[1] for it in buf.items] == [2, 3, 4]
    picks = [buf.items[i] for i in buf.draw(10, np.random.default_rng(0))]
    assert len(picks) == 3 and {p[1] for p in picks} == {2, 3, 4}  # each failure once
    assert len(buf.draw(2, np.random.default_rng(0))) == 2


def test_online_config_is_validated():
    with pytest.raises(ValueError, match="rounds"):
        OnlineConfig(scene="washer", rounds=0)
    with pytest.raises(ValueError, match="batch needs"):
        OnlineConfig(scene="washer", failures_per_batch=0, offline_per_batch=0)


def test_online_round_trains_on_its_failures(ti_cpu, tmp_path):
    from scenes.env import GarmentPileEnv

    torch.manual_seed(0)
    cfg = RetrievalNetConfig.tiny()
    model = build_model(ModuleKind.RETRIEVAL, cfg)
    start = tmp_path / "offline.pt"
    save_checkpoint(start, model, cfg, step=7, epoch=1)
    rng = np.random.default_rng(0)
    offline = [
        {"points": rng.random((4096, 3)).astype(np.float32), "index": 3, "label": 1.0}
        for _ in range(4)
    ]
    env = GarmentPileEnv(
        "basket",
        garments=2,
        resolution=0.04,
        categories=("skirt", "underpants", "hat", "top"),
        step_budget=2,
    )
    online = OnlineConfig(
        scene="basket",
        rounds=1,
        episodes_per_round=1,
        steps_per_round=2,
        failures_per_batch=4,
        offline_per_batch=4,
    )
    result = online_train(start, offline, online, tmp_path, env=env, calibration_set=offline)
    row = result.history[0]
    assert row["retrievals"] >= 1 and row["step"] == 7 + 2
    failures = round(row["retrievals"] * (1 - row["success_rate"]))
    assert result.buffer_size == failures
    reloaded, meta = load_checkpoint(result.checkpoint, kind=ModuleKind.RETRIEVAL)
    assert meta.step == 9 and meta.extra["online_history"][0]["round"] == 1
    # P_high's threshold is recalibrated on the held-out set after the round.
    assert meta.calibration is not None and meta.calibration.num_samples == len(offline)
    assert reloaded.calibration == meta.calibration
    before, _ = load_checkpoint(start, kind=ModuleKind.RETRIEVAL)
    changed = any(
        not torch.equal(a, b)
        for a, b in zip(before.state_dict().values(), reloaded.state_dict().values())
    )
    assert changed  # the optimiser really stepped


def test_an_online_batch_encodes_each_cloud_once():
    from affordance.online import batch_tensors, offline_draw

    rng = np.random.default_rng(0)
    clouds = [rng.random((96, 3)).astype(np.float32) for _ in range(3)]
    samples = [("a", clouds[0], 5, 0.0), ("b", clouds[1], 7, 1.0), ("a", clouds[0], 9, 1.0),
               ("c", clouds[2], 1, 0.0)]
    points, which, index, label = batch_tensors(samples)
    assert points.shape == (3, 96, 3) and which.tolist() == [0, 1, 0, 2]
    assert index.tolist() == [5, 7, 9, 1] and label.tolist() == [0.0, 1.0, 1.0, 0.0]
    torch.testing.assert_close(points[which[3]], torch.from_numpy(clouds[2]))
    # Encoding once per cloud gives the logits of encoding every sample's own copy.
    model = build_model(ModuleKind.RETRIEVAL, RetrievalNetConfig.tiny()).eval()
    with torch.no_grad():
        once = model.logits(points, None, which).gather(1, index.view(-1, 1)).squeeze(1)
        each = model.logits(torch.stack([torch.from_numpy(s[1]) for s in samples])).gather(
            1, index.view(-1, 1)).squeeze(1)
    torch.testing.assert_close(once, each, rtol=1e-5, atol=1e-5)

    # Offline samples come as whole clouds until the asked count is reached.
    class Clouds(list):
        cloud_ids = np.array([0, 0, 0, 1, 1, 2, 2, 2, 2])

    picked = offline_draw(Clouds(range(9)), 4, rng)
    ids = Clouds.cloud_ids[picked]
    assert len(picked) >= 4 and len(set(picked)) == len(picked)
    for c in set(ids.tolist()):  # each drawn cloud whole
        assert set(np.flatnonzero(Clouds.cloud_ids == c)) <= set(picked)
    assert len(offline_draw(list(range(9)), 5, rng)) == 5  # no cloud ids: samples
    assert offline_draw(Clouds(range(9)), 0, rng) == []


def test_a_seed_without_an_acceptable_pile_is_skipped_not_raised():
    from types import SimpleNamespace

    from affordance.online import run_policy_episodes
    from scenes.pile import PileError

    class OneRetrievalEnv:
        """Seed 1 gives no acceptable pile; every other pile is done after one retrieval."""

        def reset(self, seed):
            if seed == 1:
                raise PileError("no acceptable pile")
            self.done = False
            return SimpleNamespace(points=np.random.default_rng(seed).random(
                (96, 3)).astype(np.float32))

        def retrieve(self, point):
            self.done = True
            return SimpleNamespace(success=True)

    model = build_model(ModuleKind.RETRIEVAL, RetrievalNetConfig.tiny())
    seen = []
    stats = run_policy_episodes(model, OneRetrievalEnv(), [0, 1, 2],
                                lambda p, i, label: seen.append(label))
    assert [s["pile_seed"] for s in stats] == [0, 1, 2]
    assert "no acceptable pile" in stats[1]["skipped"]
    assert [s.get("retrieved") for s in stats] == [1, None, 1] and seen == [1.0, 1.0]
