"""Evaluate retrieval policies on held-out garment piles: a paired comparison.

CLI::

    python -m affordance.evaluate --scene washer|sofa|basket|all --policy NAME [NAME ...]
        --episodes E --seed S [--checkpoints DIR] [--out renders/eval] [--garments K]
        [--resolution M | --resolution-scale X] [--held-out-category NAME | --novel-shapes]
        [--figures] [--workers W] [--journal-only]

Pile seeds. Episode ``i`` of a run with seed ``S`` evaluates pile ``10**6 + S*1000 + i``
(``--novel-shapes``: ``2*10**6 + S*1000 + i``), with ``0 <= S < 1000`` and ``E <= 1000``, so
runs of different seeds and the two blocks never share a pile. Training piles are not in
this window: data collection (:func:`affordance.collect.pile_seed`) hashes ``(seed, index)``
to 63-bit seeds, which land in the 2*10**6 evaluation seeds with probability
2*10**6 / 2**63 (about 2e-13) each, under 1e-6 for a million training piles; small integers
below 10**6 are left to ad-hoc and test piles. Every policy meets the same piles: a
pile is built once per episode, snapshotted, and restored before each policy, and each
policy's random stream on pile ``10**6 + S*1000 + i`` is seeded by ``(S, scene, i)`` alone,
so neither the order of ``--policy`` names nor ``--workers`` changes anything.

Long runs. ``--workers W`` runs W piles at once, one process each. Every finished pile is
kept in ``.<out>.piles/`` beside ``--out`` (:mod:`affordance.evaluation.journal`): an
interrupted run, rerun with the same settings and checkpoints, goes on from there, and a
rerun with more ``--episodes`` runs only the new piles (delete the folder to free it).
``--journal-only`` (the same settings, from another shell while a run goes on, or after
one was stopped) runs nothing and writes the report of the piles done so far, marked as
interim: the first piles of the seed block that every named policy has run on.

Splits. Garment shapes are generated from the pile seed, so held-out pile seeds are new
piles *and* new garment shapes of the seen categories: the default split is already "novel
shapes". ``--novel-shapes`` evaluates a second disjoint block (and labels the report), so
its piles never coincide with the default ones. A "seen shapes" split (training garments in
new piles) cannot be drawn: the environment derives shapes from the pile seed.
``--held-out-category NAME`` (train on the other 8 categories, e.g. by collecting data with
``GarmentPileEnv(categories=...)``): evaluation piles are made of the held-out category only
(``GarmentPileEnv(categories=(NAME,))``, k garments of distinct shapes), so every retrieval
is of a garment of the unseen category.

Checkpoints (``--checkpoints DIR``), per scene and training stage (``online``: the final
modules; ``offline``: offline random-strategy data only, for ``offline`` and ``where2act``)::

    DIR/<scene>/<stage>/<module>.pt      or      DIR/<scene>/<stage>/<module>/{best,last}.pt

(the second is what ``python -m affordance.train --out DIR/<scene>/<stage>/<module>``
writes). Missing ones are reported in one line before any simulation starts.

Metrics per scene and policy: retrieval success rate (successes / attempts, the paper's
number; an attempt is a retrieval or a failed adaptation, which ends the episode like a
failed retrieval: otherwise a policy could escape a hard pile by throwing a garment out)
with a 95 % Wilson interval, garments retrieved per episode, piles cleared, adaptation
rounds per retrieval, failure reasons (retrievals and adaptations), the ``P_high``
threshold of each learned policy (calibrated, or the paper's 0.9 with
``--paper-threshold``), and the policy's decision time per step. Outputs (written into
a staging folder beside ``--out`` that replaces it once complete, so a failed run leaves
nothing half-written; ``--out`` is checked before any simulation) under ``--out``:
``results.json``, ``results.md`` and, with ``--figures``, ``figures/*.png``. Everything in
``results.json`` except ``timing`` is deterministic for a fixed seed.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
from collections.abc import Sequence

from .evaluation.checkpoints import (
    PolicyFactory,
    checkpoint_candidates,
    checkpoint_factory,
    find_checkpoints,
)
from .evaluation.config import (
    EVAL_SEED_BASE,
    MAX_ROUNDS,
    MAX_WORKERS,
    SEEDS_PER_RUN,
    EvalConfig,
    EvalError,
    EvalSplit,
    eval_pile_seed,
)
from .evaluation.episodes import EpisodeEnd, run_episode
from .evaluation.journal import EpisodeJournal, journal_path, run_fingerprint
from .evaluation.report import FORMAT, FORMAT_VERSION, EvalReport, format_table, write_report
from .evaluation.run import evaluate
from .evaluation.stats import Z95, summarise, wilson_interval
from .modules import PAPER_HIGH_THRESHOLD
from .policy import PolicyError, Stage, policy_names
from .progress import LOG, log_to_stderr

__all__ = [
    "EVAL_SEED_BASE",
    "FORMAT",
    "FORMAT_VERSION",
    "MAX_ROUNDS",
    "SEEDS_PER_RUN",
    "Z95",
    "EpisodeEnd",
    "EvalSplit",
    "EvalConfig",
    "EvalError",
    "EvalReport",
    "EpisodeJournal",
    "PolicyFactory",
    "eval_pile_seed",
    "wilson_interval",
    "checkpoint_candidates",
    "checkpoint_factory",
    "find_checkpoints",
    "evaluate",
    "run_episode",
    "summarise",
    "write_report",
    "format_table",
    "main",
]


# --------------------------------------------------------------------------- CLI


def _parser() -> argparse.ArgumentParser:
    from scenes.cli import (
        CommandParser,
        add_arch_argument,
        add_categories_argument,
        add_garments_argument,
        add_num_points_argument,
        add_out_argument,
        add_resolution_argument,
        add_scene_argument,
        add_seed_argument,
        field_default,
    )
    from taichi_garment.validation import int_range

    def default(name: str):
        return field_default(EvalConfig, name)

    p = CommandParser(
        prog="python -m affordance.evaluate",
        description="Evaluate retrieval policies on held-out garment piles (paired: every "
                    "policy meets the same piles). Pile seed of episode i: 10**6 + S*1000 + i "
                    "(novel shapes: 2*10**6 + ...); training piles use 63-bit hashed seeds.")
    add_scene_argument(p, multiple=True, required=False, default=list(default("scenes")))
    p.add_argument("--policy", nargs="+", required=True, metavar="NAME",
                   help=f"one or more of: {', '.join(policy_names())}")
    p.add_argument("--episodes", type=int_range(1, SEEDS_PER_RUN), default=default("episodes"),
                   help="piles per scene (default %(default)s)")
    add_seed_argument(p, default=default("seed"), hi=EVAL_SEED_BASE // SEEDS_PER_RUN - 1,
                      help="run seed S in [0, 1000) (default %(default)s)")
    p.add_argument("--checkpoints", metavar="DIR",
                   help="DIR/<scene>/<online|offline>/<module>.pt (or <module>/best.pt); "
                        "default: the checkpoints committed with the code")
    add_out_argument(p, default=default("out"), help="output folder")
    add_garments_argument(p)
    add_resolution_argument(p)
    add_categories_argument(p, help="restrict the garment categories, e.g. tshirt,scarf")
    split = p.add_mutually_exclusive_group()
    split.add_argument("--held-out-category", metavar="NAME",
                       help="evaluate on piles of this (unseen) category only")
    split.add_argument("--novel-shapes", action="store_true",
                       help="the second disjoint block of held-out pile seeds")
    p.add_argument("--step-budget", type=int_range(1),
                   help="actions per episode (default: 4 x the largest pile)")
    add_num_points_argument(p, default=default("num_points"))
    p.add_argument("--figures", action="store_true", help="write figures under OUT/figures")
    add_arch_argument(p)
    p.add_argument("--stage", choices=[st.value for st in Stage],
                   help="every learned policy on this stage's modules (e.g. offline, for "
                        "runs without the online stage; default: each policy's own)")
    p.add_argument("--paper-threshold", action="store_true",
                   help=f"P_high at the paper's fixed {PAPER_HIGH_THRESHOLD} instead of each "
                        "retrieval checkpoint's calibrated threshold")
    p.add_argument("--workers", type=int_range(1, MAX_WORKERS), default=default("workers"),
                   help="piles run at once, one process each (default %(default)s; the "
                        "results do not depend on it)")
    p.add_argument("--journal-only", action="store_true",
                   help="run no pile: report on the piles the journal beside --out holds for "
                        "every policy (an interim report of a run under way or interrupted)")
    p.add_argument("--quiet", action="store_true", help="no per-episode progress lines")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    from scenes.cli import CliError, parse_command_line, prepare_output
    from scenes.pile import PileError

    a, status = parse_command_line(_parser(), argv)
    if a is None:
        return status
    try:
        config = EvalConfig(
            scenes=tuple(a.scene), policies=tuple(a.policy), episodes=a.episodes, seed=a.seed,
            checkpoints=a.checkpoints, out=str(a.out), garments=a.garments,
            resolution=a.resolution, resolution_scale=a.resolution_scale,
            categories=tuple(a.categories) if a.categories else None,
            held_out_category=a.held_out_category, novel_shapes=a.novel_shapes,
            step_budget=a.step_budget, num_points=a.num_points, figures=a.figures,
            arch=a.arch, stage=a.stage, paper_threshold=a.paper_threshold, workers=a.workers,
            journal_only=a.journal_only)
        # The output folder first (a file, unwritable, someone else's files: one line),
        # then the checkpoints, all before any simulation; the report is written into a
        # staging folder that replaces --out only once it is complete.
        stage = prepare_output(pathlib.Path(config.out), marker="results.json")
        with stage:
            # Finished piles survive an interruption here; a rerun goes on from them.
            journal = EpisodeJournal(journal_path(stage.target), run_fingerprint(config))
            log_to_stderr()
            progress = None if a.quiet else LOG.info
            report = evaluate(config, None, progress, journal)
            staged = write_report(report, stage.path)
            stage.commit()
        paths = {k: stage.target / p.relative_to(stage.path) for k, p in staged.items()}
    except (EvalError, PolicyError, ValueError, PileError, CliError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"interrupted: the finished piles are kept in {journal_path(a.out)}; rerun "
              "the same command to go on", file=sys.stderr)
        return 130
    print(format_table(report))
    print(f"wrote {', '.join(str(p) for p in paths.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
