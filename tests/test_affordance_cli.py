"""Every command line declares the shared flags alike (scenes.cli) and fails fast."""

from __future__ import annotations

import pytest

from scenes.config import (
    DEFAULT_ARCH,
    GARMENT_COUNT_RANGE,
    OBSERVATION_POINTS,
    RESOLUTION_RANGE_M,
    RESOLUTION_SCALE_RANGE,
    scene_names,
)

# Each CLI's parser and the arguments it requires besides the shared flags.
CLIS = {
    "scenes.build": ([], True),
    "affordance.collect": (["--out", "o", "--piles", "1"], True),
    "affordance.train": (["--module", "retrieval", "--data", "d"], False),
    "affordance.evaluate": (["--policy", "random"], False),
    "affordance.pipeline": ([], True),
}


def _parser(name: str):
    import importlib

    mod = importlib.import_module(name)
    if name == "scenes.build":
        from scenes.cli import scene_parser

        return scene_parser("build", "")
    if name == "affordance.pipeline":  # its parser is built inside main
        from scenes.cli import CommandParser

        captured = {}
        real = CommandParser.parse_known_args

        def grab(self, args=None, namespace=None):
            captured["p"] = self
            raise SystemExit(0)

        CommandParser.parse_known_args = grab
        try:
            mod.main([])
        finally:
            CommandParser.parse_known_args = real
        return captured["p"]
    return mod._parser()


def _parse(name, extra, capsys):
    base, scene_needed = CLIS[name]
    argv = (["washer"] if scene_needed else []) + base + extra
    try:
        return _parser(name).parse_args(argv), None
    except SystemExit as stop:
        assert stop.code == 2
        err = [ln for ln in capsys.readouterr().err.splitlines() if ln.strip()]
        assert len(err) == 1, err
        return None, err[0]


def _has(name, flag):
    return any(flag in a.option_strings for a in _parser(name)._actions)


@pytest.mark.parametrize("name", CLIS)
def test_shared_flags_parse_and_fail_alike(name, capsys):
    lo, hi = GARMENT_COUNT_RANGE
    bad = {"--seed": ("-1", "--seed must be an integer "),  # evaluate: also < 1000
           "--garments": (str(hi + 1), f"--garments must be an integer in [{lo}, {hi}]"),
           "--resolution": ("nan", "--resolution must be in [{:g}, {:g}] m".format(
               *RESOLUTION_RANGE_M)),
           "--resolution-scale": ("nan", "--resolution-scale must be in [{:g}, {:g}] x".format(
               *RESOLUTION_SCALE_RANGE)),
           "--arch": ("tpu", "--arch: invalid choice: 'tpu'"),
           "--categories": ("cape", "--categories: unknown category 'cape'"),
           "--num-points": ("8", "--num-points must be an integer >= 16")}
    checked = 0
    for flag, (value, message) in bad.items():
        if not _has(name, flag):
            continue
        args, err = _parse(name, [flag, value], capsys)
        assert args is None and message in err, (flag, err)
        checked += 1
    assert checked >= 2
    args, _ = _parse(name, [], capsys)
    if _has(name, "--arch"):
        assert args.arch == DEFAULT_ARCH
    if _has(name, "--num-points"):
        assert args.num_points == OBSERVATION_POINTS
    if _has(name, "--categories"):
        one, _ = _parse(name, ["--categories", "scarf,hat"], capsys)
        two, _ = _parse(name, ["--categories", "scarf", "hat"], capsys)
        assert one.categories == two.categories == ["scarf", "hat"]


@pytest.mark.parametrize("name", CLIS)
def test_scene_is_positional_or_flag_alike(name, capsys):
    base, _ = CLIS[name]
    p = _parser(name)
    a = p.parse_args(["sofa", *base])
    b = p.parse_args(["--scene", "sofa", *base])
    want = ["sofa"] if name == "affordance.evaluate" else "sofa"
    assert a.scene == b.scene == want
    args, err = _parse(name, ["--scene", "kitchen"], capsys)
    assert args is None and "unknown scene 'kitchen'; valid scenes: basket, sofa, washer" in err


def test_defaults_come_from_the_dataclasses(capsys):
    from affordance.collect import CollectConfig
    from affordance.evaluate import EvalConfig
    from affordance.train import TrainConfig

    c, _ = _parse("affordance.collect", [], capsys)
    assert (c.retrievals_per_pile, c.seed, c.num_points, c.arch) == (
        CollectConfig.retrievals_per_pile, CollectConfig.seed, CollectConfig.num_points,
        CollectConfig.arch)
    e, _ = _parse("affordance.evaluate", [], capsys)
    assert (str(e.out), e.episodes, e.scene) == (EvalConfig.out, EvalConfig.episodes,
                                                 list(EvalConfig.scenes))
    t, _ = _parse("affordance.train", [], capsys)
    assert (str(t.out), t.lr, t.val_fraction) == (TrainConfig.out, TrainConfig.lr,
                                                   TrainConfig.val_fraction)


def test_evaluate_all_means_the_registry():
    from affordance.evaluate import EvalConfig

    assert EvalConfig(scenes=("all",), policies=("random",)).scenes == scene_names()
