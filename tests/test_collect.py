"""Data collection: per-pile seeding, parallel workers, resume after a kill, Ray backend.

The simulator tests use 2-garment washer piles at a coarse 4 cm resolution, 512-point
clouds and 1 retrieval (plus one more from the smaller pile after a success: the snapshot
chain) + 1 pick-and-place per pile, so a pile takes seconds."""

from __future__ import annotations

import dataclasses
import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from affordance import collect as C
from affordance import collect_backends as CB
from affordance import collect_job as CJ
from affordance import collect_sink as CS
from affordance.data import (
    AdaptationSample,
    RetrievalSample,
    SampleKind,
    read_manifest,
    read_shard,
)
from affordance.dataset import ShardDataset

ROOT = pathlib.Path(__file__).resolve().parents[1]
# No snapshot chain (one retrieval per pile; the chain has its own test): a retrieval of
# these small piles costs ~15 s here.
SMALL = dict(scene="washer", piles=2, retrievals_per_pile=1, pick_place_per_pile=1, seed=7,
             garments=2, resolution=0.04, num_points=512, progress=False, chain=False)
R, Q = SMALL["retrievals_per_pile"], SMALL["pick_place_per_pile"]


def _cfg(out, **kw) -> C.CollectConfig:
    return C.CollectConfig(out=str(out), **{**SMALL, **kw})


def _load(root: pathlib.Path, kind: SampleKind) -> dict[str, np.ndarray]:
    """Every sample of a dataset directory, in a canonical order (pile, then action)."""
    m = read_manifest(root / kind.value)
    parts = []
    for sh in m["shards"]:
        shard = read_shard(root / kind.value / sh["file"], kind)  # clouds per sample
        parts.append({k: v for k, v in shard.items() if k != "categories"})
    a = {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}
    keys = ([a["action_index"]] if kind is SampleKind.RETRIEVAL
            else [a["place_index"], a["pick_index"]])
    order = np.lexsort([*keys, a["pile_seed"]])
    return {k: v[order] for k, v in a.items()}


def _piles(root: pathlib.Path, kind: SampleKind) -> list[int]:
    return sorted(_load(root, kind)["pile_seed"].tolist())


def _skipped(root: pathlib.Path, kind: SampleKind | None = None) -> set[int]:
    """Seeds of the piles skipped (for ``kind`` samples only, or for any kind)."""
    p = root / CS.SKIPPED
    if not p.exists():
        return set()
    return {d["pile_seed"] for d in json.loads(p.read_text())["piles"]
            if kind is None or d["kind"] == kind.value}


def _assert_same(a: pathlib.Path, b: pathlib.Path, piles: set[int] | None = None) -> None:
    for kind in (SampleKind.RETRIEVAL, SampleKind.ADAPTATION):
        x, y = _load(a, kind), _load(b, kind)
        if piles is not None:
            keep = np.isin(x["pile_seed"], list(piles))
            x = {k: v[keep] for k, v in x.items()}
        assert x.keys() == y.keys()
        for k in x:
            if x[k].dtype.kind == "f":
                np.testing.assert_array_equal(x[k], y[k], err_msg=f"{kind.value} {k}")
            else:
                assert (x[k] == y[k]).all(), f"{kind.value} {k}"


# --------------------------------------------------------------------------- no simulator


def test_pile_seeds_are_deterministic_and_distinct():
    seeds = [C.pile_seed(0, i) for i in range(200)]
    assert seeds == [C.pile_seed(0, i) for i in range(200)]
    assert len(set(seeds)) == 200 and all(0 <= s < 2**63 for s in seeds)
    # A hash of (seed, index), not seed + index: neighbouring runs share no piles.
    assert not set(seeds) & {C.pile_seed(1, i) for i in range(200)}
    with pytest.raises(ValueError):
        C.pile_seed(-1, 0)


def test_action_sampling_is_seeded_by_the_pile_and_skips_padding():
    rng = np.random.default_rng(0)
    pts = rng.random((50, 3)).astype(np.float32)
    padded = np.concatenate([pts, pts[:14]])  # a padded observation repeats points
    a = CJ.sample_retrieval_indices(padded, 50, CJ.action_rng(11, SampleKind.RETRIEVAL))
    b = CJ.sample_retrieval_indices(padded, 50, CJ.action_rng(11, SampleKind.RETRIEVAL))
    assert (a == b).all()
    assert sorted(a.tolist()) == list(range(50))  # each distinct point once, no repeat
    c = CJ.sample_retrieval_indices(padded, 5, CJ.action_rng(12, SampleKind.RETRIEVAL))
    assert not (c == a[:5]).all()
    pairs = CJ.sample_pick_place_indices(padded, 200, CJ.action_rng(11, SampleKind.ADAPTATION))
    assert pairs.shape == (200, 2) and (pairs[:, 0] != pairs[:, 1]).all() and pairs.max() < 50
    assert len(np.unique(pairs[:, 1])) > 40  # the place is spread over the cloud
    # Padding changes nothing: the draws depend on the distinct points only.
    assert (CJ.sample_pick_place_indices(pts, 200, CJ.action_rng(11, SampleKind.ADAPTATION))
            == pairs).all()
    assert len(CJ.sample_pick_place_indices(pts[:1], 3, np.random.default_rng(0))) == 0


def test_config_validation_and_cli_errors(tmp_path, capsys):
    with pytest.raises(C.CollectError, match="valid scenes: basket, sofa, washer"):
        _cfg(tmp_path, scene="laundromat")
    for bad in (dict(piles=0), dict(retrievals_per_pile=0, pick_place_per_pile=0),
                dict(workers=0), dict(address="x:1"), dict(categories=("cape",))):
        with pytest.raises(C.CollectError):
            _cfg(tmp_path, **bad)
    assert _cfg(tmp_path, categories=("Scarf",)).categories == ("scarf",)
    rc = C.main(["--scene", "nope", "--out", str(tmp_path), "--piles", "1"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "valid scenes" in err[0]
    (tmp_path / "file").write_text("x")
    assert C.main(["--scene", "washer", "--out", str(tmp_path / "file"), "--piles", "1"]) == 2
    assert "is an existing file; give a folder" in capsys.readouterr().err


def test_ray_backend_without_ray_says_how_to_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError
    with pytest.raises(C.CollectError, match=r'pip install "taichi-garment\[ray\]"'):
        CB.ray_init(None)


def test_pipeline_heatmap_png(tmp_path):
    from affordance.pipeline import save_heatmap

    pts = np.random.default_rng(0).random((300, 3)).astype(np.float32)
    save_heatmap(tmp_path / "h.png", pts, pts[:, 2], "test", view=(22.0, 180.0))
    assert (tmp_path / "h.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _fake(kind: SampleKind, seed: int):
    pts = np.random.default_rng(seed % 1000).random((16, 3)).astype(np.float32)
    common = dict(points=pts, garment_ids=np.zeros(16, int), categories=("scarf",),
                  scene="washer", pile_seed=seed)
    if kind is SampleKind.RETRIEVAL:
        return RetrievalSample(**common, action_point=pts[0], label=1)
    return AdaptationSample(**common, pick_point=pts[0], place_point=pts[1], points_after=pts)


def test_resume_plan_redoes_only_the_missing_kinds(tmp_path):
    cfg = _cfg(tmp_path, num_points=16, piles=3)
    todo = C.plan(cfg)
    jobs, done = todo.jobs, todo.already
    assert done == 0 and [j.pile_seed for j in jobs] == [C.pile_seed(7, i) for i in range(3)]
    s0, s1 = C.pile_seed(7, 0), C.pile_seed(7, 1)
    # Pile 0 fully on disk; pile 1's retrieval shard written, its adaptation one not (a
    # crash between the two writes).
    sink = CS.Sink(cfg)
    sink.writers[SampleKind.RETRIEVAL].extend([_fake(SampleKind.RETRIEVAL, s) for s in (s0, s1)])
    sink.writers[SampleKind.ADAPTATION].add(_fake(SampleKind.ADAPTATION, s0))
    sink.close()
    todo = C.plan(cfg, CS.Sink(cfg))
    jobs = todo.jobs
    assert todo.already == 1 and todo.rejected == []
    assert [(j.index, j.retrievals, j.pick_places) for j in jobs] == [(1, 0, Q), (2, R, Q)]
    # A pile that gave no samples is recorded, so it is not redone either: the next seed of
    # the stream takes its place (--piles counts accepted piles).
    CS.Sink(cfg).write(C.PileResult(jobs[1], [], [], {}, {}, skipped="pile: spilled"))
    todo = C.plan(cfg, CS.Sink(cfg))
    assert todo.already == 1 and [j.index for j in todo.jobs] == [1, 3]
    assert todo.rejected == [C.pile_seed(7, 2)] and not todo.exhausted
    with pytest.raises(C.CollectError, match="other settings"):
        CS.Sink(_cfg(tmp_path, num_points=16, retrievals_per_pile=5))
    with pytest.raises(C.CollectError, match="other settings"):
        CS.Sink(_cfg(tmp_path, num_points=16, chain=not SMALL["chain"]))


def test_pick_pass_config(tmp_path):
    ckpt = tmp_path / "place.pt"
    with pytest.raises(C.CollectError, match="no such place checkpoint"):
        _cfg(tmp_path, retrievals_per_pile=0, place_checkpoint=str(ckpt))
    ckpt.write_bytes(b"x")
    with pytest.raises(C.CollectError, match="--retrievals-per-pile 0"):
        _cfg(tmp_path, place_checkpoint=str(ckpt))
    cfg = _cfg(tmp_path, retrievals_per_pile=0, place_checkpoint=str(ckpt))
    assert cfg.kinds == (SampleKind.ADAPTATION,) and cfg.dir_name(SampleKind.ADAPTATION) == "pick"
    assert _cfg(tmp_path).dir_name(SampleKind.ADAPTATION) == "adaptation"
    assert "crc32" in cfg.sample_settings()["place_checkpoint"]


# --------------------------------------------------------------------------- simulator


SOFA_JOB = dict(scene="sofa", index=0, pile_seed=3, garments=2, resolution=0.04,
                categories=("skirt", "underpants", "hat", "top"), num_points=512)


class ChainEnv:
    """A stand-in pile of 3 garments stacked in z (8 points each): a retrieval at a point
    of the top garment left succeeds and removes it, anywhere else it fails. Snapshots are
    the set of garments left."""

    def __init__(self):
        self.left = [0, 1, 2]

    def reset(self, seed):
        self.left = [0, 1, 2]
        return self.observe()

    @property
    def garments_left(self):
        return len(self.left)

    def observe(self):
        from types import SimpleNamespace

        rng = np.random.default_rng(len(self.left))
        pts = np.concatenate([rng.random((8, 3)) * 0.1 + (0, 0, 0.2 * g) for g in self.left])
        ids = np.repeat(self.left, 8)
        return SimpleNamespace(points=pts.astype(np.float32), garment_ids=ids,
                               categories=("top", "skirt", "hat"),
                               garments_left=len(self.left))

    def snapshot(self):
        return tuple(self.left)

    def restore(self, snap):
        self.left = list(snap)

    def retrieve(self, point):
        from types import SimpleNamespace

        from scenes.env import OutcomeReason

        top = max(self.left)
        ok = point[2] >= 0.2 * top
        if ok:
            self.left.remove(top)
        reason = OutcomeReason.SUCCESS if ok else OutcomeReason.OTHERS_DRAGGED_OUT
        return SimpleNamespace(success=ok, reason=reason)


def test_retrievals_continue_on_the_smaller_pile(monkeypatch):
    # R = 4 random retrievals per pile size: each level has points of the top garment
    # among them, so the chain goes 3 -> 2 -> 1 garments; without it, the full pile only.
    monkeypatch.setattr(CJ, "_env_for", lambda job: ChainEnv())
    job = CJ.PileJob(**SOFA_JOB, retrievals=4, pick_places=0)
    res = CJ.collect_pile(job)
    assert res.levels == {3: 4, 2: 4, 1: 4}
    visible = [len(set(s.garment_ids.tolist())) for s in res.retrieval]
    assert visible == [3] * 4 + [2] * 4 + [1] * 4
    # Every label is the outcome on its own level's pile.
    for s in res.retrieval:
        assert s.label == int(s.action_point[2] >= 0.2 * s.garment_ids.max())
    assert CJ.collect_pile(job).retrieval[5].action_index == res.retrieval[5].action_index
    flat = CJ.collect_pile(dataclasses.replace(job, chain=False))
    assert flat.levels == {3: 4}


def test_pick_pass_places_at_the_place_modules_argmax(ti_cpu, tmp_path):
    import torch

    from affordance.checkpoint import save_checkpoint
    from affordance.modules import ModuleKind, build_model, config_class

    torch.manual_seed(0)
    model = build_model(ModuleKind.PLACE, config_class(ModuleKind.PLACE).tiny())
    path = save_checkpoint(tmp_path / "place.pt", model, model.config, step=0, epoch=0)
    res = CJ.collect_pile(CJ.PileJob(**SOFA_JOB, retrievals=0, pick_places=2,
                                     place_checkpoint=str(path)))
    assert len(res.adaptation) == 2
    for s in res.adaptation:
        with torch.no_grad():
            scores = model.eval()(torch.from_numpy(s.points)[None],
                                  torch.tensor([s.pick_index]))[0]
        assert s.place_index == int(torch.argmax(scores))


@pytest.fixture(scope="module")
def two_workers(tmp_path_factory):
    out = tmp_path_factory.mktemp("two_workers")
    stats = C.collect(_cfg(out, workers=2))
    return out, stats


def test_two_local_workers_write_every_pile_once(two_workers):
    out, stats = two_workers
    seeds = [C.pile_seed(SMALL["seed"], i) for i in range(SMALL["piles"])]
    assert stats.piles_done == SMALL["piles"]
    for kind, per_pile in ((SampleKind.RETRIEVAL, R), (SampleKind.ADAPTATION, Q)):
        # A pile is skipped per kind: one whose retrieval was dropped still gives its
        # pick-and-places (at stop 29, before tethers kept the stretch a grasp found, the
        # second pile's retrieval diverged: a particle over SolverConfig.max_speed).
        built = sorted(set(seeds) - _skipped(out, kind))
        assert built
        m = read_manifest(out / kind.value)
        assert m["sample_kind"] == kind.value and m["num_points"] == SMALL["num_points"]
        assert m["meta"]["collect"]["washer"]["retrievals_per_pile"] == R
        # One shard per pile, every built pile exactly once with all its samples (the
        # retrievals of a pile: R per pile size of its snapshot chain).
        assert sorted(p for sh in m["shards"] for _, p in sh["piles"]) == built
        if kind is SampleKind.RETRIEVAL:
            assert all(sh["num_samples"] >= per_pile for sh in m["shards"])
            assert sum(sh["num_samples"] for sh in m["shards"]) == stats.retrievals
        else:
            assert all(sh["num_samples"] == per_pile for sh in m["shards"])
            assert _piles(out, kind) == sorted(built * per_pile)
            assert m["meta"]["place_source"] == "random"
    a = _load(out, SampleKind.ADAPTATION)
    assert (a["label"] == 255).all() and a["points_after"].shape == a["points"].shape
    assert not np.array_equal(a["points_after"], a["points"])  # the action moved cloth
    r = _load(out, SampleKind.RETRIEVAL)
    np.testing.assert_array_equal(r["action_point"],
                                  r["points"][np.arange(len(r["points"])), r["action_index"]])
    assert set(r["label"].tolist()) <= {0, 1} and stats.retrievals == len(r["label"])
    assert len(ShardDataset(out / "retrieval", "retrieval", split="all")) == len(r["label"])


def test_killed_run_resumes_with_every_pile_once_and_same_samples(two_workers, tmp_path):
    ref, _ = two_workers
    out = tmp_path / "killed"
    cmd = [sys.executable, "-m", "affordance.collect", "--out", str(out), "--workers", "1",
           "--no-progress"]
    for k, v in SMALL.items():
        if k not in ("progress", "chain"):
            cmd += [f"--{k.replace('_', '-')}", str(v)]
    cmd += [] if SMALL["chain"] else ["--no-chain"]
    proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    manifest = out / "adaptation" / "manifest.json"
    try:
        deadline = time.monotonic() + 150
        while time.monotonic() < deadline and proc.poll() is None:
            if manifest.is_file() and read_manifest(manifest.parent)["num_samples"] > 0:
                break
            time.sleep(0.1)
        assert proc.poll() is None, "the collector ended before it could be killed"
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # its own session: only the collector
        proc.wait()
    on_disk = set(_piles(out, SampleKind.ADAPTATION))
    assert 1 <= len(on_disk) < SMALL["piles"]
    # Resume (1 worker here, 2 in the reference run), bounded by --max-piles; stopping
    # early at the bound is tested without the simulator (test_collect_robust).
    first = C.collect(_cfg(out, workers=1, max_piles=1))
    assert first.piles_done == 1 and first.piles_already_done == len(on_disk)
    assert not first.stopped_early
    assert C.collect(_cfg(out, workers=1)).piles_done == 0  # nothing left to do
    assert _skipped(out) == _skipped(ref)
    for kind in (SampleKind.RETRIEVAL, SampleKind.ADAPTATION):
        assert _piles(out, kind) == _piles(ref, kind)  # no pile lost, none twice
    _assert_same(ref, out)  # 1 vs 2 workers, killed or not: the same samples


def test_ray_backend_gives_the_same_shards(two_workers, tmp_path):
    ray = pytest.importorskip("ray")
    ref, _ = two_workers
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        stats = C.collect(_cfg(tmp_path, piles=2, workers=2, backend="ray"))
    finally:
        ray.shutdown()
    assert stats.piles_done == 2
    for kind in (SampleKind.RETRIEVAL, SampleKind.ADAPTATION):
        m = read_manifest(tmp_path / kind.value)
        assert m["sample_kind"] == kind.value and m["num_points"] == SMALL["num_points"]
    first_two = {C.pile_seed(SMALL["seed"], i) for i in range(2)}
    _assert_same(ref, tmp_path, piles=first_two)
