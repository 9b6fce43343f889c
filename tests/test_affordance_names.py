"""Distinct names for distinct things; checkpoints do not depend on class names."""

from __future__ import annotations

import torch

import affordance.data as D
import affordance.dataset as DS
import affordance.evaluate as E
import affordance.modules as M
import affordance.train as T
from affordance.checkpoint import load_checkpoint, save_checkpoint


def test_distinct_names():
    assert {s.value for s in DS.DataSplit} == {"train", "val", "all"}
    assert E.EvalSplit.NOVEL_SHAPES.value == "novel_shapes"
    for mod in (D, DS, E, M, T):
        assert not hasattr(mod, "Split") and not hasattr(mod, "RetrievalConfig")
    assert callable(T.validate) and not hasattr(T, "evaluate")
    import scenes.config

    assert scenes.config.RetrievalConfig is not M.RetrievalNetConfig


def test_checkpoint_stores_no_class_name_and_loads(tmp_path):
    cfg = M.RetrievalNetConfig.tiny()
    model = M.build_model("retrieval", cfg)
    path = save_checkpoint(tmp_path / "r.pt", model, cfg, step=1, epoch=1)
    payload = torch.load(path, weights_only=True)
    assert "RetrievalNetConfig" not in repr(payload) and "RetrievalConfig" not in repr(payload)
    loaded, meta = load_checkpoint(path, kind="retrieval")
    assert loaded.config == cfg and meta.epoch == 1
