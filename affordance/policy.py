"""Retrieval policies: the paper's affordance policy, its ablations and the baselines.

A policy maps an observation to one :class:`Action` (retrieve at a point, or pick-and-place
to reorganise the pile)::

    policy = make_policy("full", retrieval=..., pick=..., place=..., rng=rng)
    policy.reset(rng)                  # a new episode (and, optionally, a new random stream)
    action = policy.act(observation)   # Action(kind=RETRIEVE, point=...) or PICK_PLACE

Policies (the registry names of :func:`make_policy`):

* ``full``: :class:`AffordancePolicy`, the paper's rule: while ``P_high`` (the fraction of
  points whose retrieval affordance exceeds the high threshold: the retrieval model's
  calibrated one, see :func:`~.modules.calibrate_high_threshold`, or the paper's 0.9 when
  it has none or ``p_high_threshold=0.9`` is asked for) is below 0.1 and fewer than 3 adaptation
  rounds ran since the last retrieval, pick at the argmax of ``A_pick`` and place at the
  argmax of ``A_place`` for that pick; then retrieve at the argmax of ``A_retrieve``.
  ``rounds-0`` .. ``rounds-3`` cap the rounds at 0..3 (``rounds-3`` is ``full``).
* ablations: ``no-adaptation`` (retrieve at once), ``no-pick`` (random pick, learned place),
  ``no-place`` (learned pick, random place), ``random-adaptation`` (3 random pick-and-place
  rounds before every retrieval, the paper's "3-rand").
* ``offline``: ``full`` on modules trained on the offline (random-strategy) data only.
* ``where2act``: a Where2Act-style retrieval affordance trained on offline data only, no
  adaptation (the ``no-adaptation`` class on the offline retrieval checkpoint).
* baselines: ``random`` (a random cloud point), ``heuristic`` (the highest point on the sofa
  and in the basket; in the washer the point nearest the door, smallest x, towards the
  camera), ``support`` (ground-truth segmentation and support relation,
  :func:`scenes.judge.support_relation`: a garment nothing rests on, grasped at its centre).

Randomness is explicit: every random choice draws from the ``numpy.random.Generator`` given
to the constructor or to :meth:`Policy.reset`, never from global state.
"""

from __future__ import annotations

import dataclasses
import enum
import os
from collections.abc import Callable, Mapping, Sequence
from typing import Any, Protocol, runtime_checkable

import numpy as np
import torch

from scenes.config import FixtureKind, SceneConfig
from scenes.judge import ActionKind, support_relation

from .modules import PAPER_HIGH_THRESHOLD, AffordanceModel, ModuleKind, high_affordance_ratio

__all__ = [
    "ActionKind",
    "Action",
    "Policy",
    "EnvAware",
    "PolicyError",
    "AdaptationTrigger",
    "PointSource",
    "AffordanceMaps",
    "AffordancePolicy",
    "RandomPolicy",
    "HeuristicRule",
    "HeuristicPolicy",
    "SupportRelationPolicy",
    "support_relation",
    "choose_free_garment",
    "PolicySpec",
    "POLICY_SPECS",
    "policy_names",
    "make_policy",
]


class PolicyError(ValueError):
    """A policy that cannot be built (unknown name, missing module or checkpoint)."""


def _point(value: Any, name: str) -> tuple[float, float, float]:
    arr = np.asarray(value, dtype=np.float64).reshape(-1)
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be 3 finite coordinates (m), got {value!r}")
    return (float(arr[0]), float(arr[1]), float(arr[2]))


@dataclasses.dataclass(frozen=True)
class Action:
    """One decision. ``RETRIEVE`` uses ``point``; ``PICK_PLACE`` uses ``pick`` and ``place``
    (all (3,) m, world frame, stored as float tuples so an action is hashable and JSON-able).

    ``p_high`` is the ``P_high`` of the retrieval map the decision was made on (None for
    policies without one); ``rounds`` is the adaptation round this pick-and-place is (1, 2,
    ...), or for a retrieval the number of rounds that preceded it.
    """

    kind: ActionKind
    point: tuple[float, float, float] | None = None
    pick: tuple[float, float, float] | None = None
    place: tuple[float, float, float] | None = None
    p_high: float | None = None
    rounds: int = 0

    def __post_init__(self) -> None:
        set_ = object.__setattr__
        set_(self, "kind", ActionKind(self.kind))
        if self.kind is ActionKind.RETRIEVE:
            if self.point is None or self.pick is not None or self.place is not None:
                raise ValueError("a RETRIEVE action takes point only")
            set_(self, "point", _point(self.point, "point"))
        else:
            if self.pick is None or self.place is None or self.point is not None:
                raise ValueError("a PICK_PLACE action takes pick and place only")
            set_(self, "pick", _point(self.pick, "pick"))
            set_(self, "place", _point(self.place, "place"))
        if self.p_high is not None:
            set_(self, "p_high", float(self.p_high))
        if self.rounds < 0:
            raise ValueError(f"rounds must be >= 0, got {self.rounds}")

    @classmethod
    def retrieve(cls, point, **kw) -> Action:
        return cls(ActionKind.RETRIEVE, point=point, **kw)

    @classmethod
    def pick_place(cls, pick, place, **kw) -> Action:
        return cls(ActionKind.PICK_PLACE, pick=pick, place=place, **kw)

    def to_dict(self) -> dict[str, Any]:
        d = {"kind": self.kind.value, "rounds": self.rounds, "p_high": self.p_high}
        if self.kind is ActionKind.RETRIEVE:
            d["point"] = list(self.point)
        else:
            d.update(pick=list(self.pick), place=list(self.place))
        return d


@runtime_checkable
class Policy(Protocol):
    """``act(observation) -> Action``; ``reset(rng)`` starts an episode. ``observation`` is
    a :class:`scenes.env.Observation` (only ``points``, ``garment_ids`` are read here)."""

    name: str

    def reset(self, rng: np.random.Generator | None = None) -> None: ...

    def act(self, observation) -> Action: ...


@runtime_checkable
class EnvAware(Protocol):
    """A policy with privileged access to the simulator (ground-truth baselines): the
    evaluator calls ``bind(env)`` once per environment, before the first episode."""

    def bind(self, env) -> None: ...


def _rng(rng: np.random.Generator | None, who: str) -> np.random.Generator:
    if rng is None:
        raise PolicyError(f"{who} is random: pass rng=numpy.random.Generator")
    if not isinstance(rng, np.random.Generator):
        raise PolicyError(f"{who}: rng must be a numpy.random.Generator, got "
                          f"{type(rng).__name__}")
    return rng


def _points(observation) -> np.ndarray:
    pts = np.asarray(observation.points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise ValueError(f"observation points must be (N, 3) with N > 0, got {pts.shape}")
    return pts


# --------------------------------------------------------------------------- learned policy


class AdaptationTrigger(enum.Enum):
    """When to adapt before a retrieval."""

    P_HIGH = "p_high"  # the paper's rule: while P_high < fraction (up to max_rounds)
    ALWAYS = "always"  # exactly max_rounds rounds before every retrieval ("3-rand")


class PointSource(enum.Enum):
    """Where a pick or place point comes from."""

    LEARNED = "learned"  # argmax of the module
    RANDOM = "random"  # a uniformly random cloud point


@dataclasses.dataclass(frozen=True)
class AffordanceMaps:
    """Per-point scores (N,) over one cloud; ``pick``/``place`` None where not computed.
    ``place`` is the place map for the pick at ``pick_index``; ``high_threshold`` is the
    score above which a retrieval point counts as high."""

    points: np.ndarray
    retrieval: np.ndarray
    pick: np.ndarray | None = None
    place: np.ndarray | None = None
    pick_index: int | None = None
    place_index: int | None = None
    high_threshold: float = PAPER_HIGH_THRESHOLD

    @property
    def p_high(self) -> float:
        return float(high_affordance_ratio(torch.from_numpy(self.retrieval),
                                           self.high_threshold).item())


def _check_module(model: AffordanceModel | None, kind: ModuleKind, who: str,
                  required: bool) -> AffordanceModel | None:
    if model is None:
        if required:
            raise PolicyError(f"{who} needs a {kind.value} module")
        return None
    if not isinstance(model, AffordanceModel) or model.kind is not kind:
        got = getattr(model, "kind", type(model).__name__)
        raise PolicyError(f"{who}: expected a {kind.value} module, got {got}")
    return model


class AffordancePolicy:
    """Retrieve at the argmax of ``A_retrieve``, adapting first when the map is poor.

    Args:
        retrieval, pick, place: the modules (put in eval mode here). ``pick``/``place`` may
            be None where the matching source is RANDOM or ``max_rounds`` is 0.
        p_high_threshold: a point is "high" when its retrieval score exceeds this; None:
            the retrieval model's calibrated threshold (``retrieval.calibration``), or the
            paper's 0.9 when it has none.
        p_high_fraction: adapt while ``P_high`` is below this.
        max_rounds: adaptation rounds allowed per retrieval decision (0: never adapt).
        trigger: the paper's ``P_HIGH`` rule, or ``ALWAYS`` (fixed rounds).
        pick_source, place_source: learned argmax or a random cloud point (ablations).
        rng: needed only when a source is RANDOM.
    """

    def __init__(
        self,
        retrieval: AffordanceModel,
        pick: AffordanceModel | None = None,
        place: AffordanceModel | None = None,
        *,
        p_high_threshold: float | None = None,
        p_high_fraction: float = 0.1,
        max_rounds: int = 3,
        trigger: AdaptationTrigger = AdaptationTrigger.P_HIGH,
        pick_source: PointSource = PointSource.LEARNED,
        place_source: PointSource = PointSource.LEARNED,
        rng: np.random.Generator | None = None,
        name: str = "affordance",
    ) -> None:
        self.name = name
        if p_high_threshold is None:
            cal = getattr(retrieval, "calibration", None)
            self.threshold_source = "calibrated" if cal and cal.threshold is not None else "paper"
            p_high_threshold = PAPER_HIGH_THRESHOLD if cal is None else cal.high_threshold
        else:
            self.threshold_source = "given"
        if not 0.0 < p_high_threshold < 1.0:
            raise PolicyError(f"p_high_threshold must be in (0, 1), got {p_high_threshold}")
        if not 0.0 <= p_high_fraction <= 1.0:
            raise PolicyError(f"p_high_fraction must be in [0, 1], got {p_high_fraction}")
        if max_rounds < 0:
            raise PolicyError(f"max_rounds must be >= 0, got {max_rounds}")
        self.trigger = AdaptationTrigger(trigger)
        self.pick_source = PointSource(pick_source)
        self.place_source = PointSource(place_source)
        adapts = max_rounds > 0
        self.retrieval = _check_module(retrieval, ModuleKind.RETRIEVAL, name, True)
        self.pick = _check_module(pick, ModuleKind.PICK, name,
                                  adapts and self.pick_source is PointSource.LEARNED)
        self.place = _check_module(place, ModuleKind.PLACE, name,
                                   adapts and self.place_source is PointSource.LEARNED)
        for m in (self.retrieval, self.pick, self.place):
            if m is not None:
                m.eval()  # dropout off, batch-norm running statistics: deterministic scores
        needs_rng = adapts and PointSource.RANDOM in (self.pick_source, self.place_source)
        self._rng = _rng(rng, name) if needs_rng else rng
        self.p_high_threshold = float(p_high_threshold)
        self.p_high_fraction = float(p_high_fraction)
        self.max_rounds = int(max_rounds)
        self.rounds = 0  # adaptation rounds since the last retrieval decision
        self.last_maps: AffordanceMaps | None = None

    def reset(self, rng: np.random.Generator | None = None) -> None:
        self.rounds = 0
        self.last_maps = None
        if rng is not None:
            self._rng = _rng(rng, self.name)

    # Scores -----------------------------------------------------------------------------
    def _device(self) -> torch.device:
        return next(self.retrieval.parameters()).device

    def _scores(self, model: AffordanceModel, pts: torch.Tensor,
                pick_index: int | None = None) -> np.ndarray:
        with torch.no_grad():
            pick = None if pick_index is None else torch.tensor([pick_index], device=pts.device)
            return model(pts, pick)[0].float().cpu().numpy()

    def _tensor(self, pts: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(pts, dtype=np.float32))[None].to(
            self._device())

    def retrieval_scores(self, points: np.ndarray) -> np.ndarray:
        return self._scores(self.retrieval, self._tensor(points))

    def p_high(self, retrieval_scores: np.ndarray) -> float:
        return float(np.mean(np.asarray(retrieval_scores) > self.p_high_threshold))

    def affordance_maps(self, observation) -> AffordanceMaps:
        """All maps the modules give for ``observation`` (for figures): retrieval, pick,
        and place for the argmax pick (only the modules this policy has)."""
        pts = _points(observation)
        t = self._tensor(pts)
        retrieval = self._scores(self.retrieval, t)
        pick = self._scores(self.pick, t) if self.pick is not None else None
        pick_index = int(np.argmax(pick)) if pick is not None else None
        place = place_index = None
        if self.place is not None and pick_index is not None:
            place = self._scores(self.place, t, pick_index)
            place_index = int(np.argmax(place))
        return AffordanceMaps(pts, retrieval, pick, place, pick_index, place_index,
                              self.p_high_threshold)

    # Decision ---------------------------------------------------------------------------
    def should_adapt(self, p_high: float) -> bool:
        if self.rounds >= self.max_rounds:
            return False
        if self.trigger is AdaptationTrigger.ALWAYS:
            return True
        return p_high < self.p_high_fraction

    def act(self, observation) -> Action:
        pts = _points(observation)
        t = self._tensor(pts)
        retrieval = self._scores(self.retrieval, t)
        p_high = self.p_high(retrieval)
        if self.should_adapt(p_high):
            if self.pick_source is PointSource.LEARNED:
                pick_scores = self._scores(self.pick, t)
                pick_index = int(np.argmax(pick_scores))
            else:
                pick_scores, pick_index = None, int(self._rng.integers(len(pts)))
            if self.place_source is PointSource.LEARNED:
                place_scores = self._scores(self.place, t, pick_index)
                place_index = int(np.argmax(place_scores))
            else:
                place_scores, place_index = None, int(self._rng.integers(len(pts)))
            self.rounds += 1
            self.last_maps = AffordanceMaps(pts, retrieval, pick_scores, place_scores,
                                            pick_index, place_index, self.p_high_threshold)
            return Action.pick_place(pts[pick_index], pts[place_index], p_high=p_high,
                                     rounds=self.rounds)
        rounds, self.rounds = self.rounds, 0  # the count is per retrieval decision
        self.last_maps = AffordanceMaps(pts, retrieval, high_threshold=self.p_high_threshold)
        return Action.retrieve(pts[int(np.argmax(retrieval))], p_high=p_high, rounds=rounds)


# --------------------------------------------------------------------------- baselines


class RandomPolicy:
    """Retrieve at a uniformly random cloud point."""

    def __init__(self, rng: np.random.Generator | None = None, name: str = "random") -> None:
        self.name = name
        self._rng = _rng(rng, name)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        if rng is not None:
            self._rng = _rng(rng, self.name)

    def act(self, observation) -> Action:
        pts = _points(observation)
        return Action.retrieve(pts[int(self._rng.integers(len(pts)))])


class HeuristicRule(enum.Enum):
    HIGHEST = "highest"  # top-down scenes: the top of the pile is most likely free
    NEAREST_DOOR = "nearest_door"  # washer: the garment nearest the door (smallest x)

    @classmethod
    def for_fixture(cls, fixture: FixtureKind) -> HeuristicRule:
        return cls.NEAREST_DOOR if FixtureKind(fixture) is FixtureKind.WASHER else cls.HIGHEST


class HeuristicPolicy:
    """Retrieve at the highest point, or (washer) the point nearest the door."""

    def __init__(self, rule: HeuristicRule, name: str = "heuristic") -> None:
        self.name = name
        self.rule = HeuristicRule(rule)

    def reset(self, rng: np.random.Generator | None = None) -> None:
        pass

    def act(self, observation) -> Action:
        pts = _points(observation)
        # The washer door faces -x (the camera stands at x = -1.7 m): smallest x is nearest.
        i = np.argmax(pts[:, 2]) if self.rule is HeuristicRule.HIGHEST else np.argmin(pts[:, 0])
        return Action.retrieve(pts[int(i)])


def choose_free_garment(relation: Mapping[int, set[int]], garment_ids: np.ndarray) -> int:
    """The visible garment that nothing rests on; ties (and the no-free-garment case, when
    support is cyclic or every garment is covered) go to fewest garments on top, then most
    visible points (the most exposed), then the lowest index."""
    ids, counts = np.unique(np.asarray(garment_ids), return_counts=True)
    if len(ids) == 0:
        raise ValueError("no visible garment")

    def key(i: int):
        g = int(ids[i])
        on_top = len(relation.get(g, ()))
        return (on_top, -int(counts[i]), g)

    return int(ids[min(range(len(ids)), key=key)])


class SupportRelationPolicy:
    """Ground-truth segmentation + support relation: grasp a garment nothing rests on at its
    centre (the cloud point of that garment nearest the centroid of its visible points).

    ``relation``: a callable returning garment -> garments resting on it; :meth:`bind` sets
    it to the environment's ``support_relation`` (the one rule,
    :func:`scenes.judge.support_relation`, with the scene's parameters).
    """

    def __init__(self, relation: Callable[[], Mapping[int, set[int]]] | None = None,
                 name: str = "support") -> None:
        self.name = name
        self._relation = relation

    def bind(self, env) -> None:
        if not callable(getattr(env, "support_relation", None)):
            raise PolicyError(f"{self.name} needs an environment with support_relation()")
        self._relation = env.support_relation

    def reset(self, rng: np.random.Generator | None = None) -> None:
        pass

    def act(self, observation) -> Action:
        if self._relation is None:
            raise PolicyError(f"{self.name} needs the ground-truth support relation: bind(env)")
        pts = _points(observation)
        gids = np.asarray(observation.garment_ids)
        g = choose_free_garment(self._relation(), gids)
        mine = pts[gids == g]
        centre = mine[int(np.argmin(np.linalg.norm(mine - mine.mean(0), axis=1)))]
        return Action.retrieve(centre)


# --------------------------------------------------------------------------- registry


class Stage(enum.Enum):
    """Which training stage a checkpoint comes from."""

    ONLINE = "online"  # offline data, then the online hard-example stage (the paper's final)
    OFFLINE = "offline"  # offline random-strategy data only


@dataclasses.dataclass(frozen=True)
class PolicySpec:
    """What a registry entry needs: learned modules (from ``stage`` checkpoints) and
    whether it draws random numbers."""

    name: str
    description: str
    modules: tuple[ModuleKind, ...] = ()
    stage: Stage = Stage.ONLINE
    random: bool = False
    build: Callable[..., Any] | None = dataclasses.field(default=None, compare=False,
                                                       repr=False)

    @property
    def learned(self) -> bool:
        return bool(self.modules)


_RETRIEVAL, _PICK, _PLACE = ModuleKind.RETRIEVAL, ModuleKind.PICK, ModuleKind.PLACE


def _affordance(**kw):
    def build(*, retrieval, pick, place, rng, fixture, name, p_high_threshold=None):
        return AffordancePolicy(retrieval, pick, place, rng=rng, name=name,
                                p_high_threshold=p_high_threshold, **kw)
    return build


def _specs() -> dict[str, PolicySpec]:
    specs = [
        PolicySpec("full", "affordance policy, P_high rule, up to 3 adaptation rounds",
                   (_RETRIEVAL, _PICK, _PLACE), build=_affordance(max_rounds=3)),
        PolicySpec("no-adaptation", "retrieve at the argmax of A_retrieve at once", (_RETRIEVAL,),
                   build=_affordance(max_rounds=0)),
        PolicySpec("no-pick", "adaptation with a random pick and the learned place",
                   (_RETRIEVAL, _PLACE), random=True,
                   build=_affordance(pick_source=PointSource.RANDOM)),
        PolicySpec("no-place", "adaptation with the learned pick and a random place",
                   (_RETRIEVAL, _PICK), random=True,
                   build=_affordance(place_source=PointSource.RANDOM)),
        PolicySpec("random-adaptation", "3 random pick-and-place rounds before each retrieval",
                   (_RETRIEVAL,), random=True,
                   build=_affordance(trigger=AdaptationTrigger.ALWAYS,
                                     pick_source=PointSource.RANDOM,
                                     place_source=PointSource.RANDOM)),
        PolicySpec("offline", "the full policy on offline-only modules",
                   (_RETRIEVAL, _PICK, _PLACE),
                   Stage.OFFLINE, build=_affordance(max_rounds=3)),
        PolicySpec("where2act", "Where2Act-style: offline retrieval affordance, no adaptation",
                   (_RETRIEVAL,), Stage.OFFLINE, build=_affordance(max_rounds=0)),
        PolicySpec("random", "retrieve at a random cloud point", random=True,
                   build=lambda *, rng, name, **_: RandomPolicy(rng, name=name)),
        PolicySpec("heuristic", "highest point (sofa, basket) / nearest the door (washer)",
                   build=lambda *, fixture, name, **_: HeuristicPolicy(
                       HeuristicRule.for_fixture(fixture), name=name)),
        PolicySpec("support", "ground-truth segmentation + support relation, garment centre",
                   build=lambda *, name, **_: SupportRelationPolicy(name=name)),
    ]
    for k in range(4):
        specs.append(PolicySpec(f"rounds-{k}", f"the full policy with at most {k} rounds",
                                (_RETRIEVAL, _PICK, _PLACE) if k else (_RETRIEVAL,),
                                build=_affordance(max_rounds=k)))
    return {s.name: s for s in specs}


POLICY_SPECS: dict[str, PolicySpec] = _specs()


def policy_names() -> tuple[str, ...]:
    return tuple(POLICY_SPECS)


def policy_spec(name: str) -> PolicySpec:
    key = str(name).strip().lower()
    if key not in POLICY_SPECS:
        raise PolicyError(f"unknown policy {name!r}; valid: {', '.join(policy_names())}")
    return POLICY_SPECS[key]


def _fixture(scene: str | SceneConfig | FixtureKind | None) -> FixtureKind | None:
    if scene is None or isinstance(scene, FixtureKind):
        return scene
    if isinstance(scene, SceneConfig):
        return scene.fixture
    try:
        return FixtureKind(str(scene).strip().lower())
    except ValueError:
        from scenes.config import get_scene

        try:
            return get_scene(str(scene)).fixture
        except ValueError as e:
            raise PolicyError(str(e)) from None


def _load(value, kind: ModuleKind, who: str) -> AffordanceModel:
    if isinstance(value, AffordanceModel):
        return _check_module(value, kind, who, True)
    from .checkpoint import CheckpointError, load_checkpoint

    try:
        model, _ = load_checkpoint(os.fspath(value), kind=kind)
    except CheckpointError as e:
        raise PolicyError(f"{who}: {e}") from None
    return model


def make_policy(
    name: str,
    *,
    rng: np.random.Generator | None = None,
    scene: str | SceneConfig | FixtureKind | None = None,
    retrieval: AffordanceModel | os.PathLike | str | None = None,
    pick: AffordanceModel | os.PathLike | str | None = None,
    place: AffordanceModel | os.PathLike | str | None = None,
    p_high_threshold: float | None = None,
) -> Any:
    """The policy registered as ``name``. Learned modules are models or checkpoint paths;
    those a policy does not use are ignored, those it needs and lacks are one error line.
    ``scene`` (a name, config or fixture) is needed by ``heuristic``; ``rng`` by the random
    ones. ``p_high_threshold`` (learned policies): None, the retrieval checkpoint's
    calibrated threshold; 0.9, the paper's."""
    spec = policy_spec(name)
    given = {_RETRIEVAL: retrieval, _PICK: pick, _PLACE: place}
    missing = [k.value for k in spec.modules if given[k] is None]
    if missing:
        raise PolicyError(f"policy {spec.name!r} needs {spec.stage.value} module(s): "
                          f"{', '.join(missing)}")
    models = {k: (_load(given[k], k, spec.name) if k in spec.modules else None)
              for k in (_RETRIEVAL, _PICK, _PLACE)}
    if spec.random:
        _rng(rng, spec.name)
    fixture = _fixture(scene)
    if spec.name == "heuristic" and fixture is None:
        raise PolicyError("policy 'heuristic' needs scene= (its rule depends on the fixture)")
    extra = {"p_high_threshold": p_high_threshold} if spec.learned else {}
    return spec.build(retrieval=models[_RETRIEVAL], pick=models[_PICK], place=models[_PLACE],
                      rng=rng,
                      fixture=fixture, name=spec.name, **extra)


def required_modules(
    names: Sequence[str], stage: Stage | None = None
) -> dict[Stage, set[ModuleKind]]:
    """The (stage, module) checkpoints a set of policies needs (``stage``: every learned
    policy on that stage's modules instead of its own)."""
    out: dict[Stage, set[ModuleKind]] = {}
    for n in names:
        spec = policy_spec(n)
        if spec.modules:
            out.setdefault(stage or spec.stage, set()).update(spec.modules)
    return out
