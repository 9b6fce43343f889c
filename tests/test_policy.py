"""Policies, the adaptation rule, the evaluation harness and its figures.

The rule and the statistics are tested with fake modules (fixed scores, no simulator); one
small simulated evaluation (2 garments, 0.04 m edges, untrained tiny models) runs every
registered policy, and the CLI runs twice from tiny checkpoints to check determinism.
"""

import dataclasses
import json

import numpy as np
import pytest
import torch
from torch import nn

from affordance.checkpoint import save_checkpoint
from affordance.evaluate import (
    EVAL_SEED_BASE,
    EvalConfig,
    EvalError,
    EvalSplit,
    eval_pile_seed,
    evaluate,
    find_checkpoints,
    format_table,
    main,
    run_episode,
    summarise,
    wilson_interval,
    write_report,
)
from affordance.modules import (
    AffordanceModel,
    HighThreshold,
    ModuleKind,
    build_model,
    config_class,
)
from affordance.policy import (
    Action,
    ActionKind,
    AdaptationTrigger,
    AffordancePolicy,
    HeuristicPolicy,
    HeuristicRule,
    PointSource,
    PolicyError,
    Stage,
    SupportRelationPolicy,
    choose_free_garment,
    make_policy,
    policy_names,
    policy_spec,
    support_relation,
)
from scenes.config import FixtureKind, SupportConfig

SMALL = ("skirt", "underpants", "hat", "top")  # compact: coarse piles fit the fixtures


# --------------------------------------------------------------------------- fakes


class FakeModule(AffordanceModel):
    """Fixed scores: ``fn(points (N,3) ndarray, pick_index | None) -> (N,) scores``."""

    def __init__(self, kind, fn):
        nn.Module.__init__(self)  # skip the config check: there is no network
        self.kind = kind
        self.fn = fn
        self.anchor = nn.Parameter(torch.zeros(1))  # gives the policy a device
        self.calls = 0

    def forward(self, points, pick=None):
        self.calls += 1
        idx = None if pick is None else int(pick[0])
        return torch.as_tensor(self.fn(points[0].numpy(), idx), dtype=torch.float32)[None]


class Obs:
    def __init__(self, points, garment_ids=None):
        self.points = np.asarray(points, dtype=np.float32)
        n = len(self.points)
        self.garment_ids = np.zeros(n, np.int32) if garment_ids is None else garment_ids


def cloud(n=50, seed=0):
    return Obs(np.random.default_rng(seed).uniform(-0.3, 0.3, (n, 3)))


def fakes(high_fraction=0.0):
    """Retrieval: ``high_fraction`` of points at 0.95 (the last one highest), the rest 0.5.
    Pick: peaks at point 7. Place: peaks at (pick + 3) mod N (depends on the pick)."""

    def retrieval(p, _):
        s = np.full(len(p), 0.5)
        k = int(round(high_fraction * len(p)))
        if k:
            s[-k:] = 0.95
            s[-1] = 0.99
        return s

    def pick(p, _):
        s = np.zeros(len(p))
        s[7] = 1.0
        return s

    def place(p, i):
        s = np.zeros(len(p))
        s[(i + 3) % len(p)] = 1.0
        return s

    return (FakeModule(ModuleKind.RETRIEVAL, retrieval), FakeModule(ModuleKind.PICK, pick),
            FakeModule(ModuleKind.PLACE, place))


# --------------------------------------------------------------------------- pure logic


def test_wilson_interval_known_values():
    # Reference values: Wilson (1927) score interval, z = 1.96 (as scipy's binomtest gives).
    cases = {(0, 10): (0.0, 0.27753), (10, 10): (0.72247, 1.0), (5, 10): (0.23659, 0.76341),
             (8, 10): (0.49016, 0.94332)}
    for (k, n), (lo, hi) in cases.items():
        got = wilson_interval(k, n)
        assert got == pytest.approx((lo, hi), abs=1e-3), (k, n)
    assert wilson_interval(0, 0) == (0.0, 1.0)
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_action_is_validated_and_frozen():
    a = Action.retrieve(np.array([0.1, 0.2, 0.3]))
    assert a.kind is ActionKind.RETRIEVE and a.point == (0.1, 0.2, 0.3)
    with pytest.raises(AttributeError):
        a.point = (0, 0, 0)
    with pytest.raises(ValueError, match="finite"):
        Action.retrieve([0.0, np.nan, 0.0])
    with pytest.raises(ValueError, match="pick and place"):
        Action(ActionKind.PICK_PLACE, pick=(0, 0, 0))
    assert Action.pick_place((0, 0, 0), (1, 1, 1)).to_dict()["place"] == [1.0, 1.0, 1.0]


def test_adaptation_stops_after_max_rounds_and_counts_per_retrieval():
    r, pk, pl = fakes(high_fraction=0.0)  # P_high = 0 < 0.1: always wants to adapt
    policy = AffordancePolicy(r, pk, pl)
    obs = cloud()
    kinds = [policy.act(obs) for _ in range(5)]
    assert [a.kind for a in kinds] == [ActionKind.PICK_PLACE] * 3 + [ActionKind.RETRIEVE,
                                                                     ActionKind.PICK_PLACE]
    assert [a.rounds for a in kinds] == [1, 2, 3, 3, 1]  # the count resets after a retrieval
    first = kinds[0]
    assert first.pick == tuple(obs.points[7].astype(float))  # argmax of the pick module
    assert first.place == tuple(obs.points[10].astype(float))  # argmax of place | that pick
    policy.reset()
    assert policy.act(obs).rounds == 1


def test_adaptation_skipped_when_p_high_is_high():
    r, pk, pl = fakes(high_fraction=0.2)  # P_high = 0.2 >= 0.1
    policy = AffordancePolicy(r, pk, pl)
    obs = cloud()
    a = policy.act(obs)
    assert a.kind is ActionKind.RETRIEVE and a.rounds == 0
    assert a.point == tuple(obs.points[-1].astype(float))  # argmax of the retrieval map
    assert a.p_high == pytest.approx(0.2)
    assert pk.calls == 0 and pl.calls == 0  # the adaptation modules were not even run


def test_ablations_and_random_adaptation():
    obs = cloud()
    r, pk, pl = fakes(high_fraction=0.5)
    always = AffordancePolicy(r, None, None, trigger=AdaptationTrigger.ALWAYS,
                              pick_source=PointSource.RANDOM, place_source=PointSource.RANDOM,
                              rng=np.random.default_rng(0))
    kinds = [always.act(obs).kind for _ in range(4)]  # 3 rounds even though P_high is high
    assert kinds == [ActionKind.PICK_PLACE] * 3 + [ActionKind.RETRIEVE]
    r, pk, pl = fakes(high_fraction=0.0)
    a1 = AffordancePolicy(r, None, pl, pick_source=PointSource.RANDOM,
                          rng=np.random.default_rng(5)).act(obs)
    a2 = AffordancePolicy(r, None, pl, pick_source=PointSource.RANDOM,
                          rng=np.random.default_rng(5)).act(obs)
    assert a1 == a2  # explicit seeds: same generator, same random pick
    i = int(np.flatnonzero((obs.points == np.array(a1.pick, np.float32)).all(1))[0])
    assert a1.place == tuple(obs.points[(i + 3) % len(obs.points)].astype(float))
    with pytest.raises(PolicyError, match="rng"):
        AffordancePolicy(r, None, pl, pick_source=PointSource.RANDOM)
    no_adapt = AffordancePolicy(r, max_rounds=0)
    assert no_adapt.act(obs).kind is ActionKind.RETRIEVE


def test_registry_errors_are_one_line():
    with pytest.raises(PolicyError, match="valid: full, no-adaptation") as e:
        make_policy("magic")
    assert "\n" not in str(e.value)
    with pytest.raises(PolicyError, match="needs online module.*pick, place"):
        make_policy("full", retrieval=fakes()[0])
    with pytest.raises(PolicyError, match="needs scene"):
        make_policy("heuristic")
    assert policy_spec("where2act").stage.value == "offline"
    assert {"full", "no-adaptation", "no-pick", "no-place", "random-adaptation", "random",
            "heuristic", "support", "where2act", "offline"} <= set(policy_names())


def test_heuristic_and_support_baselines():
    pts = np.array([[0.0, 0, 0.1], [-0.5, 0, 0.2], [0.3, 0, 0.9]], np.float32)
    assert HeuristicRule.for_fixture(FixtureKind.WASHER) is HeuristicRule.NEAREST_DOOR
    assert HeuristicPolicy(HeuristicRule.HIGHEST).act(Obs(pts)).point[2] == pytest.approx(0.9)
    washer = make_policy("heuristic", scene="washer")
    assert washer.act(Obs(pts)).point[0] == pytest.approx(-0.5)  # smallest x: the door

    # Two sheets: garment 1 lies 1 cm above garment 0, so only garment 1 is free.
    g = np.stack(np.meshgrid(np.linspace(0, 0.2, 11), np.linspace(0, 0.2, 11)), -1).reshape(-1, 2)
    lower = np.c_[g, np.zeros(len(g))]
    upper = np.c_[g, np.full(len(g), 0.01)]
    areas = {0: np.full(len(g), 4e-4), 1: np.full(len(g), 4e-4)}  # 2 cm grid: 4 cm^2 each
    rel = support_relation({0: lower, 1: upper}, areas, SupportConfig())
    assert rel == {0: {1}, 1: set()}
    ids = np.r_[np.zeros(30, np.int32), np.ones(10, np.int32)]
    assert choose_free_garment(rel, ids) == 1
    assert choose_free_garment({0: set(), 1: set()}, ids) == 0  # tie: the most visible
    obs_pts = np.r_[lower[:30], upper[:10]]
    policy = SupportRelationPolicy(lambda: rel)
    point = np.array(policy.act(Obs(obs_pts, ids)).point)
    mine = obs_pts[ids == 1]
    centre = mine[np.argmin(np.linalg.norm(mine - mine.mean(0), axis=1))]
    assert np.allclose(point, centre)
    with pytest.raises(PolicyError, match="bind"):
        SupportRelationPolicy().act(Obs(obs_pts, ids))

    # bind() takes the environment's relation (the judge's rule with the scene's
    # parameters), not a copy of the rule with other constants.
    class Env:
        calls = 0

        def support_relation(self):
            Env.calls += 1
            return {0: {1}, 1: set()}

    bound = SupportRelationPolicy()
    bound.bind(Env())
    assert np.allclose(bound.act(Obs(obs_pts, ids)).point, centre) and Env.calls == 1
    with pytest.raises(PolicyError, match="support_relation"):
        SupportRelationPolicy().bind(object())


def test_p_high_uses_the_calibrated_threshold_unless_the_papers_is_asked_for():
    # Every retrieval score is 0.5 (0.99 for the last point): with the paper's 0.9, P_high
    # is 1/50 < 0.1 and the policy adapts; with a calibrated threshold of 0.4 (a model whose
    # held-out successes score above 0.4), P_high is 1 and it retrieves at once.
    r, pk, pl = fakes(high_fraction=0.02)
    obs = cloud()
    assert AffordancePolicy(r, pk, pl).act(obs).kind is ActionKind.PICK_PLACE
    r.calibration = HighThreshold(0.4, 0.9, 0.95, 20, 100)
    calibrated = AffordancePolicy(r, pk, pl)
    assert calibrated.p_high_threshold == 0.4 and calibrated.threshold_source == "calibrated"
    a = calibrated.act(obs)
    assert a.kind is ActionKind.RETRIEVE and a.p_high == pytest.approx(1.0)
    paper = make_policy("full", retrieval=r, pick=pk, place=pl, p_high_threshold=0.9)
    assert paper.p_high_threshold == 0.9 and paper.act(obs).kind is ActionKind.PICK_PLACE
    # A calibration that found no threshold falls back to the paper's.
    r.calibration = HighThreshold(None, 0.9, None, 0, 100)
    assert AffordancePolicy(r, pk, pl).p_high_threshold == 0.9


def test_pile_seeds_are_disjoint_from_training_and_each_other():
    held = {eval_pile_seed(s, i) for s in (0, 7) for i in range(1000)}
    novel = {eval_pile_seed(s, i, EvalSplit.NOVEL_SHAPES) for s in (0, 7) for i in range(1000)}
    assert min(held) >= EVAL_SEED_BASE and not held & novel
    assert max(novel) < 3 * EVAL_SEED_BASE
    with pytest.raises(EvalError):
        eval_pile_seed(1000, 0)
    cfg = EvalConfig(scenes=("all",), policies=("random",), held_out_category="Scarf")
    from scenes.config import scene_names

    assert cfg.scenes == scene_names() == ("basket", "sofa", "washer")  # the registry's
    assert cfg.env_categories == ("scarf",) and cfg.split is EvalSplit.HELD_OUT_CATEGORY
    with pytest.raises(EvalError, match="valid"):
        EvalConfig(policies=("nope",))


def test_missing_checkpoints_one_line(tmp_path, capsys, monkeypatch):
    # No directory: the bundled checkpoints, found there, and a miss there names them.
    import affordance.evaluation.checkpoints as bundle

    monkeypatch.setattr(bundle, "BUNDLED_CHECKPOINTS", tmp_path / "bundled")
    with pytest.raises(EvalError, match=r"bundled checkpoints.*bundled/sofa/online/pick\.pt"):
        find_checkpoints(None, ("sofa",), ("full",))
    (tmp_path / "bundled" / "sofa" / "offline").mkdir(parents=True)
    (tmp_path / "bundled" / "sofa" / "offline" / "retrieval.pt").write_bytes(b"")
    assert find_checkpoints(None, ("sofa",), ("where2act",)) == {
        ("sofa", Stage.OFFLINE, ModuleKind.RETRIEVAL):
            tmp_path / "bundled" / "sofa" / "offline" / "retrieval.pt"}
    with pytest.raises(EvalError, match=r"sofa/online/pick\.pt") as e:
        find_checkpoints(tmp_path, ("sofa",), ("full", "random"))
    assert "\n" not in str(e.value)
    assert main(["--scene", "sofa", "--policy", "where2act", "--checkpoints", str(tmp_path),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "offline/retrieval.pt" in err
    # --stage offline: the ablations look for offline modules too.
    with pytest.raises(EvalError, match=r"sofa/offline/place\.pt") as e:
        find_checkpoints(tmp_path, ("sofa",), ("no-pick", "where2act"), Stage.OFFLINE)
    assert "online" not in str(e.value)
    for name in ("retrieval", "pick", "place"):
        (tmp_path / "sofa" / "offline").mkdir(parents=True, exist_ok=True)
        (tmp_path / "sofa" / "offline" / f"{name}.pt").write_bytes(b"")
    found = find_checkpoints(tmp_path, ("sofa",), ("full", "no-place"), Stage.OFFLINE)
    assert {stage for _, stage, _ in found} == {Stage.OFFLINE} and len(found) == 3
    capsys.readouterr()
    assert main(["--scene", "sofa", "--policy", "full", "--stage", "later"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--stage: invalid choice: 'later'" in err


def test_summary_counts_retrievals():
    eps = [{"steps": [{"kind": "pick_place", "success": True, "reason": "success",
                       "rounds": 1},
                      {"kind": "retrieve", "success": True, "reason": "success", "rounds": 1},
                      {"kind": "retrieve", "success": False, "reason": "others_dragged_out",
                       "rounds": 0}], "retrieved": 1, "end": "retrieval_failed"}]
    s = summarise(eps)
    assert (s["successes"], s["retrievals"], s["adaptations"]) == (1, 2, 1)
    assert s["failure_reasons"] == {"others_dragged_out": 1}
    assert s["ci95"] == pytest.approx(wilson_interval(1, 2), abs=1e-6)
    # A failed adaptation ends its episode and is a failed attempt: a policy that throws a
    # garment out of a hard pile does not escape the count.
    eps.append({"steps": [{"kind": "pick_place", "success": False,
                           "reason": "adaptation_out_of_pile", "rounds": 1},
                          ], "retrieved": 0, "end": "adaptation_failed"})
    eps.append({"steps": [{"kind": "pick_place", "success": False,
                           "reason": "nothing_grasped", "rounds": 1},
                          {"kind": "retrieve", "success": True, "reason": "success",
                           "rounds": 1}], "retrieved": 1, "end": "cleared"})
    s = summarise(eps)
    assert (s["successes"], s["attempts"], s["retrievals"]) == (2, 4, 3)
    assert s["success_rate"] == pytest.approx(0.5) and s["failed_adaptations"] == 1
    assert s["failure_reasons"] == {"adaptation_out_of_pile": 1, "others_dragged_out": 1}
    assert s["adaptation_failures"] == {"adaptation_out_of_pile": 1, "nothing_grasped": 1}
    # A pick-and-place during which the simulation diverged ends its episode too: a
    # failed attempt, as a diverged retrieval is.
    eps.append({"steps": [{"kind": "pick_place", "success": False, "reason": "diverged",
                           "rounds": 1}], "retrieved": 0, "end": "diverged"})
    s = summarise(eps)
    assert (s["successes"], s["attempts"], s["failed_adaptations"]) == (2, 5, 2)
    assert s["failure_reasons"]["diverged"] == 1


def test_episode_ends_when_nothing_is_visible():
    # An adaptation can move every garment out of the camera's view: the episode ends
    # (end "nothing_visible") instead of the policy failing on an empty cloud.
    class Blind:
        done = False
        garments_left_ids = (0, 1)

        def __init__(self):
            self.views = [np.random.default_rng(0).random((64, 3)), np.zeros((0, 3))]

        def observe(self):
            return type("Obs", (), {"points": self.views.pop(0)})()

        def pick_place(self, pick, place):
            from scenes.env import OutcomeReason

            return type("Outcome", (), {"success": True, "reason": OutcomeReason.SUCCESS,
                                        "target": None, "moved_out": [], "sim_time": 1.0})()

    class PickPlaceOnce:
        def act(self, obs):
            return Action.pick_place(obs.points[0], obs.points[1])

    record, times = run_episode(Blind(), PickPlaceOnce())
    assert record["end"] == "nothing_visible" and len(record["steps"]) == 1 and len(times) == 1


def test_failed_adaptation_ends_the_episode_with_its_own_end():
    from scenes.env import OutcomeReason

    class Env:
        done = False
        garments_left_ids = (0, 1)

        def observe(self):
            return type("Obs", (), {"points": np.random.default_rng(0).random((64, 3))})()

        def pick_place(self, pick, place):
            self.done = True  # what GarmentPileEnv does after a failed adaptation
            return type("Outcome", (), {"success": False,
                                        "reason": OutcomeReason.ADAPTATION_OUT_OF_PILE,
                                        "target": 0, "moved_out": [], "sim_time": 1.0})()

    class PickPlaceOnce:
        def act(self, obs):
            return Action.pick_place(obs.points[0], obs.points[1])

    record, _ = run_episode(Env(), PickPlaceOnce())
    assert record["end"] == "adaptation_failed" and len(record["steps"]) == 1
    s = summarise([record])
    assert (s["attempts"], s["successes"], s["success_rate"]) == (1, 0, 0.0)


# --------------------------------------------------------------------------- simulated


def _tiny_models(seed=0):
    torch.manual_seed(seed)
    return {k: build_model(k, config_class(k).tiny()) for k in ModuleKind}


def _small(policies, **kw):
    kw = {"episodes": 1, **kw}
    return EvalConfig(scenes=("sofa",), policies=tuple(policies), seed=0, garments=2,
                      resolution=0.04, categories=SMALL, num_points=1024, **kw)


def test_every_policy_runs_an_episode(ti_cpu, tmp_path):
    models = _tiny_models()

    def factory(scene, name, rng):
        kw = {k.value: models[k] for k in policy_spec(name).modules}
        return make_policy(name, rng=rng, scene=scene, **kw)

    # rounds-1/2 are the full policy with another cap (covered by the rule tests), and
    # offline is the full policy on other checkpoints (here the same tiny models).
    names = [n for n in policy_names() if n not in ("rounds-1", "rounds-2", "offline")]
    cfg = _small(names, step_budget=1, figures=True, out=str(tmp_path))
    report = evaluate(cfg, factory)
    res = report.results["sofa"]
    assert list(res) == names
    assert res["full"]["p_high_threshold"] == 0.9  # untrained, uncalibrated: the paper's
    assert res["full"]["p_high_threshold_source"] == "paper" and "p_high_threshold" not in res[
        "random"]
    for name, s in res.items():
        steps = s["episodes"][0]["steps"]
        assert len(steps) == 1, name
        assert s["retrievals"] >= (1 if steps[-1]["kind"] == "retrieve" else 0)
        assert 0.0 <= s["ci95"][0] <= s["ci95"][1] <= 1.0
    # Same pile for every policy: the first observation is shared, so the deterministic
    # heuristic and support baselines see the same garments.
    assert {e["pile_seed"] for s in res.values() for e in s["episodes"]} == {cfg.pile_seeds()[0]}
    paths = write_report(report, tmp_path)
    assert paths["json"].is_file() and paths["markdown"].is_file()
    assert paths["figure:success"].is_file() and paths["figure:heatmap:sofa"].is_file()
    assert paths["figure:rounds"].is_file()  # rounds-0 / rounds-3 (and full) are present
    assert "| sofa | full |" in paths["markdown"].read_text()
    assert "success [95% CI]" in format_table(report)


def test_cli_from_checkpoints_is_deterministic(ti_cpu, tmp_path):
    models = _tiny_models(seed=1)
    for stage, kinds in (("online", ModuleKind), ("offline", (ModuleKind.RETRIEVAL,))):
        for k in kinds:
            m = models[k]
            save_checkpoint(tmp_path / "ck" / "sofa" / stage / k.value / "best.pt", m,
                            m.config, step=0, epoch=0)
    args = ["--scene", "sofa", "--policy", "no-pick", "where2act", "--episodes", "1",
            "--seed", "3", "--checkpoints", str(tmp_path / "ck"), "--garments", "2",
            "--resolution", "0.04", "--categories", *SMALL, "--num-points", "1024",
            "--step-budget", "2", "--quiet"]
    outs = []
    for run in ("a", "b"):
        assert main([*args, "--out", str(tmp_path / run)]) == 0
        outs.append(json.loads((tmp_path / run / "results.json").read_text()))
    a, b = ({k: v for k, v in o.items() if k != "timing"} for o in outs)
    assert a == b
    assert a["seeds"]["pile_seeds"] == {"sofa": [EVAL_SEED_BASE + 3000]}
    assert a["seeds"]["skipped"] == {"sofa": []}
    assert set(a["results"]["sofa"]) == {"no-pick", "where2act"}


def test_workers_and_resume_give_the_same_report(ti_cpu, tmp_path, monkeypatch):
    # Two worker processes, and reruns from the journal (after an interruption, with
    # another policy), find what one process finds in one go; a rerun runs only what the
    # journal lacks, and a retrained module's episodes run again.
    import affordance.evaluation.run as eval_run
    from affordance.evaluation.journal import EpisodeJournal, run_fingerprint

    models = _tiny_models(seed=2)
    ck = tmp_path / "ck" / "sofa" / "offline" / "retrieval" / "best.pt"
    save_checkpoint(ck, models[ModuleKind.RETRIEVAL], models[ModuleKind.RETRIEVAL].config,
                    step=0, epoch=0)
    cfg = _small(["where2act", "random"], step_budget=1, checkpoints=str(tmp_path / "ck"),
                 episodes=2)
    journal = EpisodeJournal(tmp_path / "journal", run_fingerprint(cfg))
    one = evaluate(cfg, journal=journal).to_dict()["results"]
    two = evaluate(dataclasses.replace(cfg, workers=2)).to_dict()["results"]
    assert two == one
    (journal.path / "sofa-0001.pkl").unlink()  # as if interrupted during the second pile
    # An interim report runs nothing and reports the piles done; a journal of other pile
    # settings is not found, and this one is left as it is.
    real_run = eval_run._SceneRunner.run
    monkeypatch.setattr(eval_run._SceneRunner, "run", lambda *a: pytest.fail("ran a pile"))
    interim = evaluate(dataclasses.replace(cfg, journal_only=True), journal=journal)
    assert {n: r["episodes"] for n, r in interim.to_dict()["results"]["sofa"].items()} == {
        n: r["episodes"][:1] for n, r in one["sofa"].items()}
    seed1 = dataclasses.replace(cfg, journal_only=True, seed=1)
    with pytest.raises(EvalError, match="no journal of an evaluation"):
        evaluate(seed1, journal=EpisodeJournal(journal.path, run_fingerprint(seed1)))
    assert (journal.path / "sofa-0000.pkl").is_file()
    ran = []
    monkeypatch.setattr(eval_run._SceneRunner, "run", lambda self, index, policies: (
        ran.append((index, sorted(policies))) or real_run(self, index, policies)))
    assert evaluate(cfg, journal=journal).to_dict()["results"] == one
    assert ran == [(1, ["random", "where2act"])]
    # A new policy runs alone on the journal's piles; the others' episodes are kept.
    ran.clear()
    more = evaluate(dataclasses.replace(cfg, policies=("random", "heuristic", "where2act")),
                    journal=journal).to_dict()["results"]
    assert ran == [(0, ["heuristic"]), (1, ["heuristic"])]
    assert {k: more["sofa"][k] for k in one["sofa"]} == one["sofa"]
    # A retrained module: its policy runs again, the random baseline does not.
    ran.clear()
    save_checkpoint(ck, _tiny_models(seed=3)[ModuleKind.RETRIEVAL],
                    models[ModuleKind.RETRIEVAL].config, step=0, epoch=0)
    evaluate(cfg, journal=journal)
    assert ran == [(0, ["where2act"]), (1, ["where2act"])]
    # More episodes or workers reuse the piles; other pile settings do not.
    assert run_fingerprint(dataclasses.replace(cfg, episodes=5, workers=2)) == journal.fingerprint
    other = EpisodeJournal(journal.path, run_fingerprint(dataclasses.replace(cfg, seed=1)))
    assert other.open() == {} and not list(journal.path.glob("*.pkl"))


def test_unbuildable_pile_is_replaced_by_the_next_seed(ti_cpu, tmp_path, monkeypatch):
    from scenes.env import GarmentPileEnv
    from scenes.pile import PileError

    cfg = _small(["heuristic", "random"], step_budget=1, out=str(tmp_path))
    bad = cfg.pile_seeds()[0]
    real_reset = GarmentPileEnv.reset

    def reset(self, *args, seed=None, **kw):
        if seed == bad:
            raise PileError("no acceptable sofa pile in 6 attempts (test)")
        return real_reset(self, *args, seed=seed, **kw)

    monkeypatch.setattr(GarmentPileEnv, "reset", reset)
    report = evaluate(cfg)
    assert report.skipped["sofa"] == [
        {"pile_seed": bad, "reason": "no acceptable sofa pile in 6 attempts (test)"}]
    used = {e["pile_seed"] for r in report.results["sofa"].values() for e in r["episodes"]}
    assert used == {eval_pile_seed(cfg.seed, 1)}  # the next seed, for both policies
    assert report.to_dict()["seeds"]["skipped"]["sofa"][0]["pile_seed"] == bad
    md = write_report(report, tmp_path)["markdown"].read_text()
    assert "replaced by the next ones" in md and str(bad) not in md  # counted, not named
