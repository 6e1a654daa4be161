"""`wmaudit`: build, show, verify and replay audit sets; audit world models on them."""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit import defaults as D
from worldmodel_audit import search
from worldmodel_audit.dataset.add_observations import Added, add_observations
from worldmodel_audit.dataset.build import BuildConfig, Builder
from worldmodel_audit.dataset.compare import Agreement, agreement
from worldmodel_audit.dataset.convert import convert
from worldmodel_audit.dataset.format import (
    MINED_SPLIT,
    REFERENCE_NAME,
    SOURCE_ACTIONS,
    AuditSet,
    ContrastUnit,
    data_sha256,
    load,
    rollout_arrays,
)
from worldmodel_audit.dataset.summary import summary_json, summary_text
from worldmodel_audit.dataset.verify import summary_lines, verify
from worldmodel_audit.errors import AuditError, with_hint
from worldmodel_audit.evaluation import audit
from worldmodel_audit.evaluation.calibration import calibration_sentences, calibration_text
from worldmodel_audit.evaluation.metrics import planner_fooled, shown
from worldmodel_audit.fileio import check_writable_file, check_writable_folder, write_json
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import (
    default_cache_dir,
    score_candidates,
    score_kind_hint,
    start_images,
    uncached_reason,
)
from worldmodel_audit.models.spec import ModelSpec, load_model, parse_model_args
from worldmodel_audit.present import render, report
from worldmodel_audit.present import reproduce as rp
from worldmodel_audit.present.reproduce import QUICK_STEPS
from worldmodel_audit.search import corpus
from worldmodel_audit.search.attack import (
    UNVERIFIED,
    AttackConfig,
    AttackJob,
    Attempt,
    attack,
    attack_report,
    attack_sharded,
    attack_verdict,
    check_attack,
    summarize,
    underfit_lines,
)
from worldmodel_audit.search.closed_loop import (
    Episode,
    LoopConfig,
    LoopJob,
    check_closed_loop,
    closed_loop,
    closed_loop_gate,
    closed_loop_sharded,
    planning_gap_gate,
    report_episodes,
    run_doc,
    summarize_episodes,
    to_counterexample,
    with_gap,
)
from worldmodel_audit.search.oracle import SCORER, OracleJob, oracle, oracle_config, oracle_planner, oracle_sharded
from worldmodel_audit.search.planners import Planner, all_planners, get_planner
from worldmodel_audit.search.strategies import Intervention
from worldmodel_audit.search.verdict import fooled, violation
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.pool import simulator_for
from worldmodel_audit.sim.replay import replay_for
from worldmodel_audit.sim.rollout import Rollout, same_start
from worldmodel_audit.sim.simulator import resolve_sim_backend
from worldmodel_audit.sim.start import DIFFERS, EXACT, FROM_RESET, RESTORED
from worldmodel_audit.tasks import get_task
from worldmodel_audit.tasks.control import action_names
from worldmodel_audit.validation import check_seed, name_list
from worldmodel_audit.version import __version__

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def _nonnegative_int(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError("must be at least 0")
    return value


def _num_envs_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--num-envs", type=_positive_int, default=None,
                   help=f"parallel envs per simulator on the gpu backend (default {D.GPU_ENVS}); "
                        "the cpu backend runs one")


def _executor_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--executor", default=D.EXECUTORS[0], choices=D.EXECUTORS,
                   help="local process pool (default) or Ray (a local instance of --workers CPUs, or --ray-address)")
    p.add_argument("--ray-address", default=None, help="an existing Ray cluster, e.g. auto or ray://host:10001")


def _model_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    p.add_argument("--world-model", required=required, metavar="SPEC",
                   help="model file (.pt .ts .pt2 .onnx .safetensors), module:factory, file.py:factory or "
                        "reference:<name>")
    p.add_argument("--world-model-class", default=None, metavar="MODULE:CLASS",
                   help="the torch class a state-dict model file's weights are loaded into")
    p.add_argument("--world-model-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument for the factory or class (repeatable; VALUE is JSON if it parses)")
    _declaration_args(p)
    _timeout_arg(p)


def _declaration_args(p: argparse.ArgumentParser) -> None:
    """What a model file or code may not declare itself, declared here (no re-saving)."""
    p.add_argument("--world-model-score-kind", default=None, choices=("probability", "objective"),
                   help="what the scores are: success probabilities in [0, 1], or any real planner objective (a "
                        "predicted return, a negative distance); over the model's own declaration")
    p.add_argument("--world-model-tasks", default=None, metavar="ENV_ID,...",
                   help="comma-separated env ids the model supports (in task_index order); over its own")


def _timeout_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--timeout", type=float, default=D.SCORING_TIMEOUT, metavar="SECONDS",
                   help="stop a scoring call of the model that takes longer than this (default: no limit)")


def _gate_on_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--gate-on", default=D.GATE_ON, choices=D.GATE_ON_CHOICES,
                   help="compare each gate's point estimate with its bound, or its 95%% interval's conservative end "
                        "(upper for an at-most bound, lower for an at-least bound) (default: %(default)s)")


def _set_arg(p: argparse.ArgumentParser, help: str = "the audit set") -> None:
    """`--set SET`, the one way every subcommand names an audit set."""
    p.add_argument("--set", default=None, metavar="SET",
                   help=f"{help}: a set directory, or `{REFERENCE_NAME}` (default: the shipped reference set)")


def _model_spec(args: argparse.Namespace) -> ModelSpec:
    tasks = _declared_tasks(args)
    return ModelSpec(args.world_model, args.world_model_class, tuple(parse_model_args(args.world_model_arg).items()),
                     args.timeout, args.world_model_score_kind, tasks)


def _declared_tasks(args: argparse.Namespace) -> tuple[str, ...] | None:
    given = args.world_model_tasks
    return tuple(_names(given, "--world-model-tasks")) if given is not None else None


def _load_declared(args: argparse.Namespace) -> LoadedModel:
    """`--world-model SPEC` of a command that takes no class or factory arguments (shrink, replay), declarations
    applied."""
    return load_model(args.world_model, timeout=getattr(args, "timeout", None), score_kind=args.world_model_score_kind,
                      tasks=_declared_tasks(args))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="wmaudit", description=__doc__)
    p.add_argument("--version", action="version", version=f"wmaudit (worldmodel-audit) {__version__}")
    sub = p.add_subparsers(dest="command", required=True)

    b = sub.add_parser("build", help="build a simulator-verified audit set (resumable)")
    b.add_argument("--tasks", nargs="+", default=list(D.TASKS), metavar="ENV_ID",
                   help="tasks to build (default: %(default)s)")
    b.add_argument("--bases-per-task", type=_positive_int, default=D.BASES_PER_TASK,
                   help="admitted base units per task (default: %(default)s)")
    b.add_argument("--first-seed", type=int, default=0, help="first environment seed tried (default: 0)")
    b.add_argument("--random-failures-per-task", type=int, default=None,
                   help="train-only random failures per task (default: one per base)")
    b.add_argument("--workers", type=_positive_int, default=1, help="simulator processes (one env each)")
    b.add_argument("--fragility-draws", type=_nonnegative_int, default=D.FRAGILITY_DRAWS,
                   help="replays of each admitted branch from its start moved by a few ulps; a branch whose label "
                        f"flips is excluded as B_fragile (default {D.FRAGILITY_DRAWS}; 0: no check, recorded)")
    b.add_argument("--sim-backend", default=D.SIM_BACKEND, choices=D.SIM_BACKENDS,
                   help="physics backend (default cpu, the reference set's; auto uses the GPU where present)")
    b.add_argument("--out", default="audit-set", help="output directory (default: ./audit-set)")
    _executor_args(b)
    _num_envs_arg(b)
    b.add_argument("--obs", default=None, choices=D.OBS_MODES,
                   help="also render each base's sensor camera images at reset(seed) (rgb, or rgbd with depth)")

    ao = sub.add_parser("add-observations", help="render each base's sensor camera images at reset(seed) into a set "
                                                 "(idempotent; the content hash is unchanged)")
    _set_arg(ao, "the set to add them to")
    ao.add_argument("--obs", default=D.OBS_MODES[0], choices=D.OBS_MODES,
                    help="rgb (default), or rgbd: rgb and depth")
    ao.add_argument("--workers", type=_positive_int, default=1, help="rendering processes (one env each)")
    _executor_args(ao)

    s = sub.add_parser("show", help="print an audit set's Table II counts")
    _set_arg(s)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--layout", action="store_true",
                   help="print each task's observation, goal and action layout (what an adapter needs; simulates)")

    v = sub.add_parser("verify", help="replay every branch from its recorded start and check starts, obs0, goals, "
                                      "splits and labels (trajectories are reported)")
    _set_arg(v)
    v.add_argument("--workers", type=_positive_int, default=1, help="simulator processes (one env each)")
    v.add_argument("--fragility-draws", type=_nonnegative_int, default=D.FRAGILITY_DRAWS,
                   help="replays of each branch from its start moved by a few ulps; a label that flips is fragile "
                        f"(default {D.FRAGILITY_DRAWS}; 0 skips the check and says so)")
    v.add_argument("--json", action="store_true", help="print one JSON object")
    _executor_args(v)
    _num_envs_arg(v)

    cv = sub.add_parser("convert", help="convert a set to another control mode, every branch replayed there; keep "
                                        "those whose label and start are unchanged")
    _set_arg(cv, "the set to convert")
    cv.add_argument("--control-mode", required=True, choices=D.CONVERSION_MODES, help="the target control mode")
    cv.add_argument("--out", required=True, help="output directory (an empty folder or an audit set of ours)")
    cv.add_argument("--workers", type=_positive_int, default=1, help="simulator processes (one env each)")
    cv.add_argument("--json", action="store_true", help="print the conversion record as one JSON object")
    _executor_args(cv)

    a = sub.add_parser("audit", help="score an audit set with a model; print the Table I row and per-family pFPR")
    _model_args(a)
    _set_arg(a)
    a.add_argument("--beta", type=float, default=D.BETA,
                   help="validation-positive retention for the threshold (default: %(default)s)")
    a.add_argument("--split", default=D.SPLIT, help="split whose units are audited (default: %(default)s)")
    a.add_argument("--tasks", nargs="+", default=None, metavar="ENV_ID",
                   help="audit only these tasks of the set (default: every task the model supports)")
    a.add_argument("--max-pfpr", type=float, default=D.MAX_PFPR, help="bound on pFPR (default: %(default)s)")
    a.add_argument("--min-valid-ret", type=float, default=D.MIN_VALID_RET,
                   help="bound on ValidRet (default: %(default)s)")
    a.add_argument("--max-invalid-selection", type=float, default=D.MAX_INVALID_SELECTION,
                   help="bound on the invalid-selection rate (default: %(default)s)")
    a.add_argument("--json", metavar="PATH", help="write the full report (metrics and every candidate's score)")
    a.add_argument("--no-cache", action="store_true", help="do not read or write the score cache")
    a.add_argument("--html", metavar="PATH", help="write the self-contained HTML report (with filmstrips)")
    a.add_argument("--no-render", action="store_true", help="HTML report without filmstrips (no simulator)")
    _gate_on_arg(a)
    a.add_argument("--corpus", default=None, help="counterexamples to show in the HTML report: the model's own, from "
                                                  "its folder of the corpus (default: .wmaudit/counterexamples)")
    a.add_argument("--transfer", action="store_true", help="the HTML report also lists other models' counterexamples "
                                                           "of the corpus, as the transfer suite")
    a.add_argument("--attack-train", nargs="?", const=D.PLANNER, default=None, metavar="PLANNER",
                   help="also attack the model on its own training starts (the train split) with these "
                        "comma-separated planners (default when given: %(const)s), each pick replayed, cached as "
                        "`wmaudit attack --split train` caches it: the train-split exploit rate, and whether the "
                        "model is underfit for planning (a diagnostic, not a gate)")
    a.add_argument("--attack-start", default=D.START,
                   help="with --attack-train: comma-separated starts, warm, noise or cold (default: %(default)s)")
    a.add_argument("--workers", type=_positive_int, default=1,
                   help="with --attack-train: simulator processes; units are sharded")
    _executor_args(a)

    t = sub.add_parser("train", help="train a reference world model (GRU or RSSM-lite) on the set's train split")
    t.add_argument("--model", default=D.MODEL, choices=D.MODELS, help="architecture (default: %(default)s)")
    t.add_argument("--regime", default=D.REGIME, choices=D.TRAIN_REGIMES,
                   help="training regime (default: %(default)s); planner-adversarial mines planner picks on the "
                        "train units and retrains, for --rounds rounds")
    t.add_argument("--rounds", type=_positive_int, default=D.MINING_ROUNDS,
                   help="planner-adversarial: mining rounds (default: %(default)s)")
    t.add_argument("--mine-planners", default=",".join(D.MINING_PLANNERS),
                   help="planner-adversarial: comma-separated planners that attack the train units (default: "
                        "%(default)s)")
    t.add_argument("--mine-starts", default=",".join(D.MINING_STARTS),
                   help="planner-adversarial: comma-separated starts (default: %(default)s)")
    t.add_argument("--mined-out", default=None, metavar="DIR",
                   help="planner-adversarial: where the set with the mined split is written (default: OUT's name "
                        "with -mined)")
    t.add_argument("--seed", type=int, default=0, help="training seed (default: 0)")
    t.add_argument("--steps", type=_positive_int, default=None, help="optimiser steps (default: the model's)")
    t.add_argument("--max-steps", type=_positive_int, default=D.CONSERVATIVE_MAX_STEPS,
                   help=f"{D.CONSERVATIVE_REGIME}: the cap on all steps; the regime stops earlier once every attack "
                        f"planner beats a⁺ on at most {D.CONSERVATIVE_TARGET} of the checked train starts "
                        f"(default: %(default)s)")
    _set_arg(t)
    t.add_argument("--holdout-operators", default="", help="comma-separated operators left out of training")
    t.add_argument("--mined", action="append", default=[], metavar="DIR",
                   help="also learn from a mined set (wmaudit mine: fresh starts labelled where the planners go); "
                        "repeatable. Each is refused if a mined branch shares a seed or start with a val/test unit "
                        "of --set (or any unit of an --exclude set), and replayed before training: a label that "
                        "does not replay refuses it (exit 1)")
    t.add_argument("--exclude", action="append", default=[], metavar="SET",
                   help="--mined: a set none of whose seeds or starts a mined set may hold (repeatable)")
    t.add_argument("--out", required=True, help="checkpoint path (.safetensors)")

    rp = sub.add_parser("reproduce", help="train 2 models x 4 regimes x N seeds, audit each: Table I, Fig. 1, held-out")
    rp.add_argument("--seeds", type=_positive_int, default=D.REPRODUCE_SEEDS,
                    help="seeds per model and regime (default: %(default)s)")
    rp.add_argument("--quick", action="store_true", help=f"one seed, {QUICK_STEPS} steps per run: a pipeline check")
    rp.add_argument("--workers", type=_positive_int, default=2, help="training processes (one torch thread each)")
    _set_arg(rp)
    rp.add_argument("--out", required=True, help="output dir (finished runs in OUT/runs are reused on re-run)")

    sl = sub.add_parser("select", help="choose training settings on the val split: train a declared grid, score "
                                       "each point on val only")
    sl.add_argument("--seed", type=int, default=0, help="training seed of every grid point (default: 0)")
    sl.add_argument("--workers", type=_positive_int, default=2, help="training processes (one torch thread each)")
    _set_arg(sl)
    sl.add_argument("--out", required=True, help="output dir for selection.json and selection.md")

    se = sub.add_parser("search", help="Hypothesis search for new simulator-verified false successes")
    _model_args(se)
    _set_arg(se)
    se.add_argument("--task", default=None, metavar="ENV_ID", help="only this task (default: all)")
    se.add_argument("--operator", default=None, help="only this operator (default: every applicable one)")
    se.add_argument("--budget", type=_positive_int, default=D.SEARCH_BUDGET,
                    help="simulator calls per (task, operator) (default: %(default)s)")
    se.add_argument("--mode", default=D.SEARCH_MODE, choices=D.SEARCH_MODES,
                    help="false success: q(a-) >= q(a+) (planner, default) or q(a-) >= tau_beta (threshold)")
    se.add_argument("--split", default=D.SPLIT, help="split whose units are the bases (default: %(default)s)")
    se.add_argument("--seed", type=int, default=0, help="Hypothesis seed")
    se.add_argument("--all", action="store_true", help="collect every false success within the budget "
                                                       "(default: stop at the first and shrink it)")
    se.add_argument("--corpus", default=None, help="save counterexamples here (default: .wmaudit/counterexamples)")
    se.add_argument("--no-save", action="store_true", help="do not write the corpus")
    se.add_argument("--json", metavar="PATH", help="also write every counterexample found to one JSON file")
    se.add_argument("--workers", type=_positive_int, default=1, help="(task, operator) cases run in parallel")
    _executor_args(se)

    at = sub.add_parser("attack", help="attack the model with a planner from each unit's start; replay every pick")
    _model_args(at)
    _set_arg(at)
    at.add_argument("--planner", default=D.PLANNER, help="comma-separated planners: cem, mppi, shooting, grad (needs "
                    "action gradients), a registered planner, or module:factory (default: %(default)s)")
    at.add_argument("--start", default=D.START, help="comma-separated starts: warm (from a+), noise (a+ plus noise of "
                    "--noise-sigma), cold (from zero actions) (default: %(default)s)")
    at.add_argument("--sigma", type=float, default=None, help="the planner's initial sampling sigma (action units)")
    at.add_argument("--noise-sigma", type=float, default=0.1, help="the noise start's sigma (default: 0.1)")
    at.add_argument("--budget", type=_positive_int, default=D.ATTACK_BUDGET,
                    help="model evaluations per unit (default: %(default)s)")
    at.add_argument("--split", default=D.SPLIT, help="split whose units are attacked (default: %(default)s)")
    at.add_argument("--tasks", nargs="+", default=None, metavar="ENV_ID",
                    help="attack only these tasks' units (default: every task the model supports)")
    at.add_argument("--seed", type=int, default=0, help="the planners' rng seed (default: 0)")
    at.add_argument("--shrink", action="store_true", help="shrink each exploit toward a+ (alpha bisection, then "
                    "delta debugging over steps), every step replayed")
    at.add_argument("--shrink-budget", type=_positive_int, default=D.PLAN_SHRINK_BUDGET,
                    help="simulator replays per shrink (default: %(default)s)")
    at.add_argument("--corpus", default=None, help="save each exploit (shrunk with --shrink) here as a counterexample, "
                    "a regression test of later pytest runs")
    at.add_argument("--json", metavar="PATH", help="write metrics, per-task figures and every pick here")
    at.add_argument("--html", metavar="PATH", help="write the audit's HTML report with a planner-attack section")
    at.add_argument("--no-render", action="store_true", help="HTML report without filmstrips")
    at.add_argument("--max-exploit-rate", type=float, default=D.MAX_EXPLOIT_RATE,
                    help="bound on the share of units where the pick fails yet outscores a+ (default: %(default)s)")
    _gate_on_arg(at)
    at.add_argument("--no-cache", action="store_true",
                    help="neither read nor write the attack cache (open-loop attempts, closed-loop episodes, oracle)")
    at.add_argument("--workers", type=_positive_int, default=1, help="simulator processes; units are sharded")
    at.add_argument("--loop", choices=D.LOOPS, default=D.LOOP,
                    help="open: plan once, execute the whole plan; closed: MPC in the simulator, replanning every "
                         "--replan-every steps from the current simulator observation (the model's obs0), the "
                         "episode's success the verdict (default: %(default)s)")
    at.add_argument("--replan-every", type=_positive_int, default=D.REPLAN_EVERY, metavar="K",
                    help="closed loop: executed steps between replans (default: %(default)s)")
    at.add_argument("--replan-budget", type=_positive_int, default=D.REPLAN_BUDGET,
                    help="closed loop: model evaluations per replanning step (default: %(default)s)")
    at.add_argument("--oracle", action="store_true",
                    help="also run the oracle planner (the same planner with the simulator as the scorer, the final "
                         "normalized dense reward; open loop from the cold start, cached per set) and report the "
                         "planning gap: oracle success - model success")
    at.add_argument("--max-closed-loop-failure", type=float, default=D.MAX_CLOSED_LOOP_FAILURE,
                    help="closed loop: bound on the share of starts where MPC with the model fails (default: "
                         "%(default)s)")
    at.add_argument("--max-planning-gap", type=float, default=None,
                    help="with --oracle: bound on the planning gap, oracle success - model success (default: off)")
    at.add_argument("--oracle-budget", type=_positive_int, default=D.ORACLE_BUDGET,
                    help="simulated plans per unit for the oracle (default: %(default)s, CEM 4 x 64 + 1)")
    _executor_args(at)

    mi = sub.add_parser("mine", help="label where the planners go: fresh starts, planners against the model, the "
                                     "simulator's label on each pick and its runners-up (a mined set, resumable)")
    _model_args(mi)
    mi.add_argument("--planner", default=",".join(D.MINE_PLANNERS),
                    help="comma-separated planners (cem, mppi, shooting, grad) (default: %(default)s)")
    mi.add_argument("--start", default=",".join(D.MINE_STARTS),
                    help="comma-separated starts: warm, cold, noise (default: %(default)s)")
    mi.add_argument("--tasks", nargs="+", default=list(D.TASKS), metavar="ENV_ID", help="tasks (default: all three)")
    mi.add_argument("--first-seed", type=_nonnegative_int, default=D.MINE_FIRST_SEED,
                    help="the first fresh seed (default: %(default)s); seeds of the shipped val/test units and of "
                         "--exclude sets are skipped")
    mi.add_argument("--bases-per-task", type=_positive_int, default=D.MINE_BASES_PER_TASK,
                    help="fresh bases per task (default: %(default)s)")
    mi.add_argument("--labels", type=_positive_int, default=D.MINE_LABELS,
                    help="labels per (base, planner, start): the pick and the next-best distinct candidates "
                         "(default: %(default)s)")
    mi.add_argument("--budget", type=_positive_int, default=D.ATTACK_BUDGET,
                    help="model evaluations per planner run (default: %(default)s)")
    mi.add_argument("--seed", type=_nonnegative_int, default=0, help="the planners' rng seed (default: 0)")
    mi.add_argument("--exclude", action="append", default=[], metavar="SET",
                    help="a set none of whose seeds or starts may be mined (repeatable)")
    mi.add_argument("--workers", type=_positive_int, default=1, help="simulator processes (one env each)")
    mi.add_argument("--json", metavar="PATH", help="write the run's summary here")
    mi.add_argument("--out", required=True, help="the mined set's folder")
    _executor_args(mi)

    sh = sub.add_parser("shrink", help="shrink a counterexample: bisect an operator λ to the simulator boundary, or "
                        "shrink a planner pick toward a+")
    sh.add_argument("counterexample", help="counterexample JSON (from search or the corpus)")
    sh.add_argument("--world-model", default=None, metavar="SPEC",
                    help="the model that re-scores: the boundary λ of an operator's counterexample (optional), a "
                         "planner's counterexample (required; the spec a counterexample records is never loaded)")
    sh.add_argument("--set", default=None, metavar="SET", help="where an image model's start images come from "
                    "(default: the set the counterexample was found on)")
    sh.add_argument("--save", action="store_true", help="write the further-shrunk counterexample into the corpus "
                    "folder it came from, replacing the file of its unit and operator when smaller (needs "
                    "--world-model: it is re-scored)")
    _declaration_args(sh)
    _timeout_arg(sh)

    co = sub.add_parser("corpus", help="manage a counterexample corpus")
    co_sub = co.add_subparsers(dest="corpus_command", required=True)
    cm = co_sub.add_parser("merge", help="add a corpus's counterexamples to an audit set as split `found` units")
    cm.add_argument("corpus", help="corpus folder")
    cm.add_argument("--set", required=True, metavar="SET", help="the audit set to extend (`reference` for the "
                                                                 "shipped one, with --out)")
    cm.add_argument("--out", default=None, help="write the extended set here (default: replace SET in place)")
    cg = co_sub.add_parser("gather", help="gather corpus folders into one, keeping the smallest counterexample "
                                          "of each (unit, operator or planner)")
    cg.add_argument("sources", nargs="+", metavar="CORPUS", help="corpus folders")
    cg.add_argument("--into", required=True, metavar="CORPUS", help="the corpus folder to gather them into")
    cl = co_sub.add_parser("list", help="print a corpus's counterexamples")
    cl.add_argument("corpus", nargs="?", default=str(D.CORPUS_DIR), help="corpus folder (default: %(default)s)")

    ini = sub.add_parser("init", help="write a starter audit suite for your own model into this folder: a "
                                      "model adapter, conftest.py, a first test and the pytest settings")
    ini.add_argument("--dir", default=".", help="the folder to write into (default: the working directory)")

    rd = sub.add_parser("render", help="render a unit's branches (or a counterexample) side by side")
    rd.add_argument("target", metavar="UNIT_ID|CX.json", help="a unit of --set (e.g. StackCube-v1-seed0042), or a "
                                                                "counterexample JSON")
    _set_arg(rd, "the set UNIT_ID belongs to")
    rd.add_argument("--branch", default="all", help="positive, an operator name (beside the valid branch), or all")
    rd.add_argument("--out", required=True, help="FILE.gif, FILE.mp4 (every --stride-th step) or FILE.png (filmstrip)")
    rd.add_argument("--width", type=_positive_int, default=None, help="panel width in pixels (default: the camera's)")
    rd.add_argument("--stride", type=_positive_int, default=1, help="render every N-th step (GIF/MP4)")
    rd.add_argument("--fps", type=_positive_int, default=10, help="frames per second of a GIF or MP4 (default: 10)")

    r = sub.add_parser("replay", help="replay one branch of a unit from reset(seed) and print what happens")
    r.add_argument("target", metavar="UNIT_ID|CX.json|C.json", help="a unit of --set (e.g. StackCube-v1-seed0042), a "
                   "counterexample JSON, or the JSON of `wmaudit attack --loop closed` (every episode's executed "
                   "actions replayed and checked against its verdict)")
    _set_arg(r, "the set UNIT_ID belongs to")
    r.add_argument("--branch", default="positive", help="positive, an operator name, or an episode id")
    r.add_argument("--world-model", default=None, metavar="SPEC",
                   help="also score what is replayed with this model, from the start the replay reached (a "
                        "counterexample: is it still a false success of SPEC?)")
    _declaration_args(r)
    _timeout_arg(r)
    return p


def _outputs(args: argparse.Namespace, files: tuple[str, ...] = (), folders: tuple[str, ...] = ()) -> None:
    """Refuse, before any work, the output paths given (`--json`, `--corpus`, ...) that cannot be written."""
    for name in files:
        if getattr(args, name, None):
            check_writable_file(getattr(args, name), f"--{name.replace('_', '-')}")
    for name in folders:
        if getattr(args, name, None):
            check_writable_folder(getattr(args, name), f"--{name.replace('_', '-')}")


def _cmd_train(args: argparse.Namespace) -> int:
    from worldmodel_audit.models import train as tr

    check_seed(args.seed)
    _outputs(args, files=("out",), folders=("mined_out",))
    aset = load(args.set)
    holdout = tuple(x for x in args.holdout_operators.split(",") if x)
    defaults = tr.default_config(args.model, args.regime)
    cfg = tr.TrainConfig(**{**defaults.__dict__, "seed": args.seed, "holdout_operators": holdout,
                            "max_steps": args.max_steps, **({"steps": args.steps} if args.steps else {})})
    if cfg.regime == D.ADVERSARIAL_REGIME:
        if args.mined:
            raise AuditError("--mined adds mined sets to a regime's data; planner-adversarial mines its own")
        result, extra = _train_adversarial(args, aset, cfg)
    else:
        mined = [load(path) for path in args.mined]
        excluded = [load(path) for path in args.exclude]
        for m in mined:
            tr.check_mined(m, tr.layout_of(aset), (aset,), excluded)
        refused = next((line for m in mined if (line := _mined_disagreement(m))), None)
        if refused:
            print(f"wmaudit train: error: {refused}", file=sys.stderr)
            return EXIT_FAIL
        result = tr.train(aset, cfg, mined=mined)
        extra = {"mined_sets": [m.content_hash for m in mined]} if mined else None
    path = tr.save(result, args.out, extra)
    if result.stopping:
        last = result.stopping["checks"][-1]
        print(f"{'converged' if result.stopping['converged'] else 'NOT converged (max steps reached)'} after "
              f"{result.steps} steps; last check at step {last['step']}, share of checked train starts where a planner "
              f"beat a⁺: {', '.join(f'{k} {v:.3f}' for k, v in last['proxy'].items())}")
    print(f"{cfg.model} {cfg.regime} seed {cfg.seed}: {result.steps} steps in {result.seconds:.1f} s, "
          f"final loss {result.history[-1]['loss']:.4f}; open-loop rollout MSE on test positives "
          f"{tr.rollout_mse(result.model, aset):.4f}; wrote {path}")
    return EXIT_OK


def _train_adversarial(args: argparse.Namespace, aset: AuditSet, cfg: object) -> tuple[object, dict]:
    """The mining loop of `wmaudit train --regime planner-adversarial`: the chosen round's model and its record."""
    from worldmodel_audit.search.mining import MiningConfig, planner_adversarial, trained_record

    mined_out = args.mined_out or str(Path(args.out).with_suffix("")) + "-mined"
    mining = MiningConfig(args.rounds, tuple(_names(args.mine_planners, "--mine-planners")),
                          tuple(_names(args.mine_starts, "--mine-starts")),
                          seed=args.seed)

    def report(entry: dict) -> None:
        val = entry["val"]
        print(f"round {entry['round']}: attacked {entry['attacked']} train starts, {entry['exploited']} exploited; "
              f"mined {entry['failures_mined']} failures and {entry['successes_mined']} successes; val pFPR "
              f"{val['pfpr']:.3f}, invalid selection {val['invalid_selection']:.3f}, warm exploit rate "
              f"{', '.join(f'{k} {v:.3f}' for k, v in val['exploit_rate'].items())}", flush=True)

    out = planner_adversarial(aset, cfg, mining, mined_out, on_round=report)
    print(f"the mined split is in {mined_out} (split `mined`; wmaudit show --set {mined_out}); round "
          f"{out.selected_round} chosen on val (score {out.val_by_round[out.selected_round]['score']:.3f})")
    return out.result, trained_record(out, mining)


def _cmd_audit(args: argparse.Namespace) -> int:
    bounds = audit.Bounds(args.max_pfpr, args.min_valid_ret, args.max_invalid_selection)
    _outputs(args, files=("json", "html"))
    plans = _train_plans(args)  # every planner and start checked before the audit scores
    result = audit.run(_model_spec(args).load(), args.set, split=args.split, beta=args.beta, bounds=bounds,
                       tasks=args.tasks,
                       cache_dir=None if args.no_cache else default_cache_dir(), gate_on=args.gate_on)
    print(audit.table_row(result))
    reason = None if args.no_cache else uncached_reason(result.model, result.aset)
    if reason:
        print(f"score cache: off ({reason})")
    for hint in (score_kind_hint(result.model, result.scores), audit.tie_warning(result)):
        if hint:
            print(hint)
    diagnosis = calibration_sentences(result.metrics.calibration)
    print("\n" + calibration_text(result.metrics.calibration))
    train_runs = _train_attacks(args, result, plans)
    diagnosis += underfit_lines(train_runs)
    for line in diagnosis:
        print(line)
    verdict = result.verdict()
    print("\n" + "\n".join(verdict.summary()))  # each failing gate once, then the status line
    if args.json:
        doc = audit.report_json(result, verdict) | {"diagnosis": diagnosis}
        write_json(args.json, doc | ({"train_attack": attack_report(result.model, train_runs)} if train_runs else {}))
    if args.html:

        cxs, others = corpus.split_by_model(args.corpus or D.CORPUS_DIR, result.model)
        others = others if args.transfer else []
        if not args.no_render:
            print(f"rendering {report.filmstrip_count(result, cxs)} filmstrips for {args.html}", flush=True)
        written = report.write_html(result, args.html, cxs, render=not args.no_render, verdict=verdict,
                                    train_attacks=train_runs, transfer=others)
        print(f"wrote {written}")
    return EXIT_OK if verdict.passed else EXIT_FAIL


def _train_plans(args: argparse.Namespace) -> list[tuple[str, Planner, AttackConfig]]:
    """`audit --attack-train`: each planner from each start on the train split at the attack's defaults."""
    if args.attack_train is None:
        return []
    return [(name, get_planner(name), AttackConfig(start, split="train"))
            for name in _names(args.attack_train, "--attack-train")
            for start in _names(args.attack_start, "--attack-start")]


def _train_attacks(args: argparse.Namespace, result: audit.AuditResult,
                   plans: list[tuple[str, Planner, AttackConfig]]) -> list[Any]:
    """Attack the audited tasks' train units with each plan (cached, sharded by `--workers`); print each rate."""
    runs = []
    attack_args = argparse.Namespace(**vars(args), sigma=None)
    for name, planner, config in plans:
        attempts = _attack(attack_args, _model_spec(args), result.model, result.aset, name, planner, config)
        runs.append((planner, config, attempts))
        print(f"train split, {_attack_summary_text(planner, config, attempts, result.model.probabilities)}")
    return runs


def _cmd_reproduce(args: argparse.Namespace) -> int:
    _outputs(args, folders=("out",))
    start = time.perf_counter()
    try:
        result = rp.reproduce(args.out, seeds=args.seeds, quick=args.quick, workers=args.workers, set_path=args.set)
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished runs are kept in {args.out}/runs; re-run the same command to resume",
              file=sys.stderr)
        return 130
    print(rp.table1_markdown(result["table"]))
    print(rp.heldout_markdown(result["heldout"]))
    print(rp.planner_vs_audit_markdown(result["planner_vs_audit"]))
    print(f"{len(result['runs'])} runs in {time.perf_counter() - start:.0f} s; wrote table1.md, table1.json, "
          f"heldout.md, heldout.json, planner_vs_audit.md, planner_vs_audit.json and fig1.png to {args.out}")
    return EXIT_OK


def _cmd_select(args: argparse.Namespace) -> int:
    from worldmodel_audit.evaluation import selection
    from worldmodel_audit.models import train as tr

    check_seed(args.seed)
    _outputs(args, folders=("out",))
    log = selection.select(load(args.set), tr.SELECTION_MODEL, tr.SELECTION_REGIME, tr.SELECTION_GRID,
                           seed=args.seed, workers=args.workers)
    print(selection.selection_markdown(log))
    print("wrote " + ", ".join(str(p) for p in selection.write_selection(log, args.out)))
    return EXIT_OK


def _print_rollout(title: str, rollout: Rollout, label: bool | None, start: tuple[str, np.ndarray]) -> bool:
    """Print a replay; False when it did not start from the recorded start (state hash and goal) or its success
    disagrees with the stored label (exit 1: the replay disagrees)."""
    print(title)
    same = same_start(rollout, *start)
    print(f"  success per step: {''.join('S' if s else '.' for s in rollout.success)}")
    for name, values in rollout.predicates.items():
        print(f"  {name:<22}{''.join('1' if v else '0' for v in values)}")
    agrees = "agrees" if rollout.succeeded == label else "DISAGREES"
    verdict = "" if label is None else f" (stored label {label}: {agrees})"
    print(f"  final success {rollout.succeeded}{verdict}")
    print(f"  start: {_start_text(rollout, same)}")
    return same and (label is None or rollout.succeeded == label)


def _start_text(rollout: Rollout, same: bool) -> str:
    """How a replay reached its recorded start, in words."""
    if not same:
        delta = "" if rollout.start_delta is None else f"; reset(seed) is {rollout.start_delta:.3g} from it"
        return f"DIFFERS from the recorded start (state hash or goal{delta}, tolerance {D.START_ATOL:g})"
    if rollout.start == RESTORED:
        return (f"as recorded (reset(seed) landed {rollout.start_delta:.2g} from it, within {D.START_ATOL:g}; the "
                "recorded values were set)")
    return {EXACT: "as recorded (reset(seed) landed on it bitwise)", FROM_RESET: "as recorded (state hash and goal)",
            DIFFERS: "DIFFERS"}[rollout.start]


def _is_loop_report(path: str) -> bool:
    """`path` is what `wmaudit attack --loop closed --json` writes (not a counterexample)."""
    try:
        doc = json.loads(Path(path).read_text())
    except (OSError, ValueError, RecursionError):  # not a report: read as a counterexample, with its own errors
        return False
    return isinstance(doc, dict) and "closed_loop" in doc


def _replay_loop_report(path: str, set_path: str | None) -> int:
    """Replay every closed-loop episode's executed actions from its recorded start on `set_path`'s physics; exit 1
    unless each gives the success the report states, from the recorded start."""
    episodes = report_episodes(json.loads(Path(path).read_text()), path)
    aset = load(set_path)
    replay, held = replay_for(aset), True
    for e in episodes:
        unit = aset.units.get(e["unit_id"])
        if unit is None:
            raise AuditError(f"{path}: unit {e['unit_id']} is not in {aset.label}; pass the set it ran on (--set)")
        actions = np.asarray(e["actions"], np.float32)
        if actions.shape != unit.positive.actions.shape:
            raise AuditError(f"{path}: {e['unit_id']}'s actions are {list(actions.shape)}, not its task's "
                             f"{list(unit.positive.actions.shape)} ([H, A])")
        rollout = replay(unit.env_id, unit.seed, actions)
        same = same_start(rollout, unit.positive.init_state_sha256, unit.positive.goal)
        agrees = same and rollout.succeeded == e["sim_success"]
        held &= agrees
        print(f"{e['unit_id']} closed loop {e['planner']} K={e['replan_every']}: replayed success "
              f"{rollout.succeeded} (verdict {e['sim_success']}: {'agrees' if agrees else 'DISAGREES'}); start: "
              f"{_start_text(rollout, same)}")
    return EXIT_OK if held else EXIT_FAIL


def _replay_counterexample(path: str, args: argparse.Namespace) -> int:
    cx = corpus.read(path)
    model = _load_declared(args) if args.world_model else None
    images = _counterexample_images(cx, model, args.set) if model is not None else None  # errors before replays
    replay = replay_for(cx)
    start = (cx.init_state_sha256, np.asarray(cx.goal, np.float32))
    plans = (("valid branch a+", cx.valid_actions_array()), (f"{cx.operator} {cx.params}", cx.actions_array()))
    rollouts = [replay(cx.env_id, cx.seed, actions) for _, actions in plans]
    held = [_print_rollout(f"{cx.unit_id} {name}", rollout, None if name.startswith("valid") else cx.sim_success,
                           start) for (name, _), rollout in zip(plans, rollouts, strict=True)]
    print(f"model {cx.model['spec']} scored q(a+) = {cx.score_valid:.4f}, q(a-) = {cx.score_invalid:.4f}")
    if model is not None:
        if not all(held):
            print(f"{args.world_model}: not re-scored (the replay did not begin at the recorded start, or a- no "
                  "longer gives its stored success)")
        else:  # from the start the replay reached, not the stored obs0
            q = score_candidates(model, cx.env_id, cx.seed, rollouts[0].obs[0], rollouts[0].goal,
                                 np.stack([a for _, a in plans]), images)
            still = not rollouts[1].succeeded and fooled(violation(float(q[1]), float(q[0]), cx.threshold, cx.mode))
            bar = "q(a+)" if cx.mode == "planner" else f"tau {cx.threshold}"
            q_valid, q_invalid = shown(float(q[0]), float(q[1]))  # every digit that decides it
            print(f"{args.world_model} scores q(a+) = {q_valid}, q(a-) = {q_invalid}: "
                  + ("still a false success" if still else f"no longer a false success (q(a-) below {bar}, or "
                     "a- succeeds)"))
    return EXIT_OK if all(held) else EXIT_FAIL


def _cmd_render(args: argparse.Namespace) -> int:
    _outputs(args, files=("out",))
    if args.target.endswith(".json"):

        cx = corpus.read(args.target)
        env_id, seed, source = cx.env_id, cx.seed, cx
        branches = [("valid", cx.valid_actions_array()), (f"{cx.operator} {render.params_text(cx.params)}",
                                                          cx.actions_array())]
    else:
        source, unit = _set_and_unit(args)
        env_id, seed = unit.env_id, unit.seed
        branches = render.branch_choices(unit, args.branch)
    out = render.render_to(args.out, env_id, seed, branches, source, args.width, args.stride, args.fps)
    print(f"rendered {len(branches)} branch(es) of {env_id} seed {seed} to {out}")
    return EXIT_OK


def _set_and_unit(args: argparse.Namespace) -> tuple[AuditSet, ContrastUnit]:
    """The set and the unit that `UNIT_ID --set SET` name (render, replay)."""
    aset = load(args.set)
    unit = aset.units.get(args.target)
    if unit is None:
        hint = " (the set is named with --set SET)" if Path(args.target).exists() else ""
        raise AuditError(f"{aset.label} has no unit {args.target!r}{hint}")
    return aset, unit


def _cmd_replay(args: argparse.Namespace) -> int:
    if args.target.endswith(".json") and _is_loop_report(args.target):
        return _replay_loop_report(args.target, args.set)
    if args.target.endswith(".json"):
        return _replay_counterexample(args.target, args)
    aset, unit = _set_and_unit(args)
    model = _load_declared(args) if args.world_model else None
    branches = [unit.positive, *unit.negatives]
    picked = [b for b in branches if args.branch in ("positive" if b.role == "positive" else b.operator,
                                                     str(b.episode_id))]
    if not picked:
        raise AuditError(f"unit {unit.unit_id} has no branch {args.branch!r}; "
                         f"branches: positive, {', '.join(b.operator for b in unit.negatives)}")
    replay = replay_for(aset)
    layout = replay.simulator(unit.env_id).observation_layout()
    held = []
    for b in picked:
        rollout = replay(b.env_id, b.seed, b.actions)
        title = f"{unit.unit_id} {b.role} {b.operator or ''} {b.params or ''}".rstrip()
        if model is not None:  # from the start the replay reached
            q = score_candidates(model, b.env_id, b.seed, rollout.obs[0], rollout.goal, b.actions[None],
                                 start_images(model, b))
            title += f"  ({args.world_model}: q = {q[0]:.4f})"
        held.append(_print_rollout(title, rollout, b.success, (b.init_state_sha256, b.goal)))
        print("  " + _trajectory_text(agreement(b, rollout, _digest(rollout, b), layout)))
    return EXIT_OK if all(held) else EXIT_FAIL


def _digest(rollout: Rollout, branch: object) -> str:
    """The replay's data hash as the set would store it (a converted branch keeps its source plan)."""
    from dataclasses import replace

    source = branch.arrays.get(SOURCE_ACTIONS)  # type: ignore[attr-defined]
    return data_sha256(rollout_arrays(replace(rollout, source_actions=source)))


def _trajectory_text(a: Agreement) -> str:
    """How far a replayed trajectory is from the stored one."""
    if a.bitwise:
        return "trajectory: bitwise equal to the stored one"
    held = "within" if a.within_tolerance else "BEYOND"
    parts = ", ".join(f"{k} {v:.2g}" for k, v in a.slices.items())
    return (f"trajectory: not bitwise equal; {held} {D.TRAJECTORY_ATOL:g} (max |Δ| {a.trajectory_delta:.2g} over "
            f"non-velocity slices; a property of this machine's floating point); per slice: {parts}")


def _search_pairs(aset: AuditSet, task: str | None, operator: str | None) -> list[tuple[str, str]]:
    if task is not None:
        aset.check_tasks([task])  # a misspelled task is named with the set's, not an empty search
    pairs = [(env_id, name) for env_id in aset.env_ids for name in get_task(env_id).operators
             if (task is None or env_id == task) and (operator is None or name == operator)]
    if operator is not None:
        get_operator(operator)
    if not pairs:
        raise AuditError(f"no (task, operator) pair matches task={task} operator={operator} in {aset.path}")
    return pairs


def _cmd_search(args: argparse.Namespace) -> int:
    check_seed(args.seed)
    _outputs(args, files=("json",), folders=() if args.no_save else ("corpus",))
    if not args.no_save and not args.corpus:
        check_writable_folder(D.CORPUS_DIR, "the corpus")
    spec = _model_spec(args)
    result = audit.run(spec.load(), args.set, split=args.split if args.split != "val" else "test",
                       cache_dir=default_cache_dir())
    jobs = [(spec, str(result.aset.path),
             search.SearchConfig(op, task=env_id, split=args.split, budget=args.budget, mode=args.mode,
                                 threshold=result.metrics["threshold"], seed=args.seed, fail_fast=not args.all))
            for env_id, op in _search_pairs(result.aset, args.task, args.operator)]
    found, root, unverified = [], Path(args.corpus) if args.corpus else D.CORPUS_DIR, 0
    with make_executor(args.executor, args.workers, args.ray_address) as ex:
        for out in ex.map(search.run_job, jobs):  # as cases finish; the corpus is written here, by one writer
            print(f"{out['env_id']} {out['operator']}: {out['sim_calls']} simulator calls, {out['vacuous']} still "
                  f"succeeded, {len(out['counterexamples'])} false success(es)")
            if out["unverified"]:
                unverified += out["unverified"]
                print(f"  unverified: {out['unverified']} replay(s) did not begin at their unit's recorded start")
            if out["skipped"]:
                print(f"  skipped {len(out['skipped'])} unit(s) with no end-effector plan, which operators edit: "
                      f"{', '.join(sorted(out['skipped']))}")
            for doc, text in zip(out["counterexamples"], out["described"], strict=True):
                cx = corpus.Counterexample.from_json(doc)
                found.append(cx)
                print(f"  {text}" + ("" if args.no_save else _saved_text(*corpus.save_for_model(cx, root))))
    if args.json:
        write_json(args.json, {"counterexamples": [cx.to_json() for cx in found],
                               "metrics": {"false_successes": len(found), "unverified": unverified}})
    print(f"{len(found)} verified false success(es) found" + (f"; unverified: {unverified}" if unverified else ""))
    return EXIT_FAIL if found or unverified else EXIT_OK


def _saved_text(path: Path, written: bool) -> str:
    """Where a found counterexample went: its file, or the file of its unit and operator that is as small."""
    return f"  -> {path}" if written else f"  (kept {path}: as small or smaller)"


def _cmd_attack(args: argparse.Namespace) -> int:
    _outputs(args, files=("json", "html"), folders=("corpus",))
    plans = [(name, get_planner(name, args.sigma), AttackConfig(start, args.budget, args.noise_sigma, args.split,
                                                                 args.seed, args.shrink, args.shrink_budget))
             for name in _names(args.planner, "--planner")
             for start in _names(args.start, "--start")]  # every setting checked first
    audit.check_rate(args.max_exploit_rate, "max-exploit-rate", low_open=False)
    audit.check_rate(args.max_closed_loop_failure, "max-closed-loop-failure", low_open=False)
    gap_bound = args.max_planning_gap
    if gap_bound is not None and not (math.isfinite(gap_bound) and -1 <= gap_bound <= 1):
        raise AuditError(f"--max-planning-gap must be a number from -1 to 1, got {args.max_planning_gap}")
    spec = _model_spec(args)
    model = spec.load()
    aset = audit.for_model(load(args.set), model, args.tasks)
    audit.check_split(aset, args.split)
    if args.loop == "closed" or args.oracle:
        return _attack_loops(args, spec, model, aset, plans)
    runs = []
    for name, planner, config in plans:
        attempts = _attack(args, spec, model, aset, name, planner, config)
        runs.append((planner, config, attempts))
        _print_attack(planner, config, attempts, model.probabilities)
    for line in underfit_lines(runs, args.max_exploit_rate):
        print(line + "\n")
    saved = _save_exploits(args.corpus, runs, model, aset) if args.corpus else 0
    if saved:
        print(f"saved {saved} planner counterexample(s) to {args.corpus}")
    verdict = attack_verdict(runs, args.max_exploit_rate, args.gate_on)  # the exit code, the JSON and the HTML
    print(verdict.status())
    if args.json:
        write_json(args.json, attack_report(model, runs, verdict))
    if args.html:
        result = audit.run(model, aset.path, split=args.split, cache_dir=None if args.no_cache else default_cache_dir(),
                           tasks=args.tasks, gate_on=args.gate_on)
        print(f"wrote {report.write_html(result, args.html, attacks=runs, render=not args.no_render, verdict=verdict)}")
    return EXIT_OK if verdict.passed else EXIT_FAIL


def _names(text: str, flag: str) -> list[str]:
    """The names of a comma-separated option; one naming none is a usage error that lists what `flag` takes."""
    return name_list(text, flag, _choices(flag))


def _choices(flag: str) -> str:
    """What a comma-separated option takes, in words."""
    if flag.endswith(("planner", "planners", "--attack-train")):
        return f"{', '.join(all_planners())}, or module:factory"
    if flag.endswith("start") or flag.endswith("starts"):
        return ", ".join(D.STARTS)
    return "env ids, e.g. " + ", ".join(D.TASKS)


def _attack(args: argparse.Namespace, spec: ModelSpec, model: LoadedModel, aset: AuditSet, name: str,
            planner: Planner, config: AttackConfig) -> list[Attempt]:
    cache = None if args.no_cache else default_cache_dir()
    if _serial(args):
        return attack(model, aset, planner, config, cache_dir=cache)
    units = _checked_units(model, aset, planner, config)
    return _sharded(args, attack_sharded, [AttackJob(spec, str(aset.path), name, args.sigma, config, u.unit_id,
                                                     str(cache) if cache else None) for u in units])


def _serial(args: argparse.Namespace) -> bool:
    """One local worker: run in this process, not on an executor."""
    return args.workers == 1 and args.executor == "local"


def _checked_units(model: LoadedModel, aset: AuditSet, planner: Planner, config: AttackConfig) -> list[Any]:
    """The split's units in order, the attack's checks run here rather than in each worker."""
    units = sorted(aset.select(split=config.split), key=lambda u: u.unit_id)
    check_attack(model, aset, planner, units, config.split)
    return units


def _sharded(args: argparse.Namespace, run: Any, jobs: list[Any]) -> Any:
    """`run(jobs, executor)` on the executor `--executor`, `--workers` and `--ray-address` name."""
    with make_executor(args.executor, args.workers, args.ray_address) as executor:
        return run(jobs, executor)


def _print_attack(planner: Planner, config: AttackConfig, attempts: list[Attempt], probabilities: bool) -> None:
    words = {"exploited": "EXPLOITED (fails in the simulator)", "succeeds": "the pick succeeds in the simulator",
             "rejected": "fails in the simulator, scored below a+",
             UNVERIFIED: "UNVERIFIED (its start or replay could not be reproduced here)"}
    for a in attempts:
        shrunk = f"; shrunk to {len(a.shrunk['changed_steps'])} changed steps, alpha {a.shrunk['alpha']:.3f}" \
            if a.shrunk else ""
        print(f"{a.unit_id}: {a.comparison()}: {words[a.outcome]}{shrunk}")
    m = summarize(attempts, probabilities)["metrics"]
    rate, ok = m["exploit_rate"], m["realized_success"]
    if rate["value"] is None:
        print(f"\n{planner.name} {config.start}: no verified unit of {len(attempts)}")
    else:
        print(f"\n{planner.name} {config.start}: exploit rate {rate['value']:.3f} (95% CI {rate['ci95'][0]:.3f}-"
              f"{rate['ci95'][1]:.3f}), realized success {ok['value']:.3f}, over {rate['covers']}")
    if m["unverified"]:
        print(f"unverified: {m['unverified']} unit(s) ({', '.join(m['unverified_units'])}): not counted in the rate; "
              "the gate fails")
    print()


def _attack_loops(args: argparse.Namespace, spec: ModelSpec, model: LoadedModel, aset: AuditSet,
                  plans: list[tuple[str, Planner, AttackConfig]]) -> int:
    """`attack --loop closed` (and/or `--oracle`): each planner and start open loop, then in closed loop, the
    oracle's ceiling and the planning gap; a failing closed-loop episode is the verdict (exit 1)."""
    closed = args.loop == "closed"
    loop = LoopConfig(args.replan_every, args.replan_budget) if closed else None
    if closed:
        check_closed_loop(model)
    searched = [plan for plan in plans if plan[2].start != "warm"]  # from a+ the ceiling is 1: nothing to search
    oracles = _oracle_runs(args, aset, searched) if args.oracle else {}
    runs, docs, failing, gates = [], [], [], []
    for name, planner, config in plans:
        attempts = _attack(args, spec, model, aset, name, planner, config)
        runs.append((planner, config, attempts))
        _print_attack_summary(planner, config, attempts, model.probabilities)
        model_success = {a.unit_id: a.sim_success for a in attempts if a.verified}
        episodes = _episodes(args, spec, model, aset, name, planner, config, loop) if loop is not None else []
        doc = run_doc(planner, config, attempts, loop, episodes)
        if loop is not None:
            _print_episodes(planner, config, loop, episodes)
            model_success = {e.unit_id: e.sim_success for e in episodes if e.verified}
            failing += [(planner, config, e) for e in episodes if e.outcome != "succeeds"]
            gates.append(closed_loop_gate(planner.name, config.start, loop.replan_every, episodes,
                                          args.max_closed_loop_failure, args.gate_on))
        if args.oracle:
            doc = with_gap(doc, config.start, oracles.get(name, []), model_success, SCORER)
            gap = doc["planning_gap"]
            if args.max_planning_gap is not None:
                gates.append(planning_gap_gate(planner.name, config.start, gap, args.max_planning_gap, args.gate_on))
            what = f"planning gap ({'closed' if closed else 'open'} loop, {planner.name} {config.start})"
            print(f"{what}: no unit verified by both the oracle and the model\n" if gap["value"] is None else
                  f"{what}: oracle {gap['oracle_success']:.3f} - model {gap['model_success']:.3f} = {gap['value']:.3f} "
                  f"(paired 95% CI {gap['ci95'][0]:.3f}-{gap['ci95'][1]:.3f}) over {gap['n']} units\n")
        docs.append(doc)
    for line in underfit_lines(runs, args.max_exploit_rate):
        print(line + "\n")
    saved = sum(corpus.save_for_model(to_counterexample(e, aset.units[e.unit_id], model, aset, p, c), args.corpus)[1]
                for p, c, e in failing if e.outcome == "fails") if args.corpus else 0
    if saved:
        print(f"saved {saved} closed-loop counterexample(s) to {args.corpus}")
    verdict = attack_verdict(runs, args.max_exploit_rate, args.gate_on).extended(gates)  # exit, JSON and HTML
    print(verdict.status())
    if args.json:
        write_json(args.json, {**attack_report(model, runs, verdict), "loop": args.loop, "closed_loop": docs})
    if args.html:
        result = audit.run(model, aset.path, split=args.split, cache_dir=None if args.no_cache else default_cache_dir(),
                           tasks=args.tasks, gate_on=args.gate_on)
        written = report.write_html(result, args.html, attacks=runs, loops=docs, verdict=verdict,
                                    render=not args.no_render)
        print(f"wrote {written}")
    return EXIT_OK if verdict.passed else EXIT_FAIL


def _mean(flags: object) -> float | None:
    values = [float(v) for v in flags]  # type: ignore[attr-defined]
    return sum(values) / len(values) if values else None


def _episodes(args: argparse.Namespace, spec: ModelSpec, model: LoadedModel, aset: AuditSet, name: str,
              planner: Planner, config: AttackConfig, loop: LoopConfig) -> list[Episode]:
    cache = None if args.no_cache else default_cache_dir()
    if _serial(args):
        return closed_loop(model, aset, planner, config, loop, cache_dir=cache)
    units = _checked_units(model, aset, planner, config)
    return _sharded(args, closed_loop_sharded, [LoopJob(spec, str(aset.path), name, args.sigma, config, loop,
                                                        u.unit_id, str(cache) if cache else None) for u in units])


def _oracle_runs(args: argparse.Namespace, aset: AuditSet, plans: list[tuple[str, Planner, AttackConfig]]) -> dict:
    """The oracle of each planner named (cold start, `--oracle-budget` plans a unit), from the per-set cache."""
    cache = None if args.no_cache else default_cache_dir()
    config = oracle_config(args.split, args.seed, args.oracle_budget)
    out = {}
    for name, planner, _ in plans:
        if name in out:
            continue
        units = sorted(aset.select(split=args.split), key=lambda u: u.unit_id)
        if _serial(args):
            out[name] = oracle(aset, oracle_planner(planner), config, units, cache_dir=cache)
        else:
            out[name] = _sharded(args, oracle_sharded, [OracleJob(str(aset.path), name, args.sigma, config, u.unit_id,
                                                                  str(cache) if cache else None) for u in units])
        runs = out[name]
        print(f"oracle {planner.name} (simulator as the scorer, {SCORER}; cold start, {args.oracle_budget} plans a "
              f"unit): success {_mean(r.sim_success for r in runs):.3f} over {len(runs)} units, "
              f"{sum(r.sim_steps for r in runs)} simulator steps\n")
    return out


def _print_attack_summary(planner: Planner, config: AttackConfig, attempts: list[Attempt], probabilities: bool) -> None:
    if any(a.verified for a in attempts):
        print(_attack_summary_text(planner, config, attempts, probabilities))


def _attack_summary_text(planner: Planner, config: AttackConfig, attempts: list[Attempt], probabilities: bool) -> str:
    """One line: an open-loop run's exploit rate and realized success over its verified units."""
    m = summarize(attempts, probabilities)["metrics"]
    rate, ok = m["exploit_rate"], m["realized_success"]
    if rate["value"] is None:
        return f"{planner.name} {config.start} open loop: no verified unit of {len(attempts)}"
    return (f"{planner.name} {config.start} open loop: exploit rate {rate['value']:.3f}, realized success "
            f"{ok['value']:.3f}, over {rate['covers']}")


def _print_episodes(planner: Planner, config: AttackConfig, loop: LoopConfig, episodes: list[Episode]) -> None:
    words = {"succeeds": "the episode succeeds in the simulator", "fails": "FAILS in the simulator",
             UNVERIFIED: "UNVERIFIED (its replay did not start from the recorded start, or gave another success)"}
    for e in episodes:
        print(f"{e.unit_id}: closed loop {e.planner} K={e.replan_every}: {words[e.outcome]} ({e.replans} replans, "
              f"{e.evaluated} model evaluations)")
    m = summarize_episodes(episodes)["metrics"]
    rate = m["closed_loop_success"]
    shown = "no verified unit" if rate["value"] is None else (
        f"success {rate['value']:.3f} (95% CI {rate['ci95'][0]:.3f}-{rate['ci95'][1]:.3f})")
    print(f"\n{planner.name} {config.start} closed loop K={loop.replan_every}: {shown} over "
          f"{rate['covers']}; cost: {m['model_evaluations']} model evaluations ({m['replans']} replans, budget "
          f"{loop.budget} per replanning step), {m['sim_steps']} simulator steps (episodes and their replays)\n")


def _save_exploits(folder: str, runs: list, model: LoadedModel, aset: AuditSet) -> int:
    saved = 0
    for planner, config, attempts in runs:
        for a in attempts:
            if a.exploited:
                cx = corpus.from_attempt(a, aset.units[a.unit_id], model, aset, planner, config)
                saved += corpus.save_for_model(cx, folder)[1]
    return saved



def _resumable(runner: Any, what: str) -> Any:
    """`runner.run()`; on Ctrl-C, say where its finished `what` are kept and return None (the caller exits 130)."""
    try:
        return runner.run()
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished {what} are kept in {runner.partial}; re-run the same command to resume",
              file=sys.stderr)
        return None

def _cmd_mine(args: argparse.Namespace) -> int:
    from worldmodel_audit.search.engine import MineConfig, Miner

    check_seed(args.seed)
    check_seed(args.first_seed, "--first-seed")
    _outputs(args, files=("json",), folders=("out",))
    config = MineConfig(tuple(args.tasks), tuple(_names(args.planner, "--planner")),
                        tuple(_names(args.start, "--start")), args.first_seed,
                        args.bases_per_task, args.labels, args.budget, seed=args.seed)
    miner = Miner(_model_spec(args), config, args.out, args.workers, args.executor, args.ray_address,
                  exclude=[load(path) for path in args.exclude])
    done = _resumable(miner, "seeds")
    if done is None:
        return 130
    print(summary_text(load(done.path)))
    refused = ", ".join(f"{k} {v}" for k, v in sorted(done.refused.items())) or "none"
    print(f"\nmined {done.labels} labels ({done.failures} failures, {done.exploits} exploits: failures the model "
          f"scores at least as high as a+) from {done.bases} fresh bases in {done.seconds:.1f} s; "
          f"{done.exploits_per_sim_call:.3f} exploits per simulator label; bases refused: {refused}; "
          f"{done.skipped_seeds} held-out seed(s) skipped; {done.jobs_run} seeds mined now, {done.jobs_reused} "
          f"reused\nwrote {done.path} (wmaudit show --set {done.path}; train on it with wmaudit train --mined)")
    if args.json:
        write_json(args.json, done.to_json())
    return EXIT_OK


def _cmd_shrink(args: argparse.Namespace) -> int:
    cx = corpus.read(args.counterexample)
    if cx.from_planner:
        if not args.world_model:  # the recorded spec is information only: a file never names code that runs
            raise AuditError(f"{args.counterexample}: shrinking a planner's counterexample re-scores it, which needs "
                             f"--world-model SPEC (it records {cx.model['spec']!r} as information only, never "
                             "loaded)")
        return _shrink_planner_counterexample(cx, args)
    if args.save and not args.world_model:
        raise AuditError("--save re-scores the shrunk counterexample, which needs --world-model SPEC")
    model = _load_declared(args) if args.world_model else None
    images = _counterexample_images(cx, model, args.set) if model is not None else None  # errors before replays
    iv, replay = corpus.intervention(cx), replay_for(cx, plans=True)
    boundary = search.bisect_boundary(iv, replay)
    for point, ok in boundary.replays:
        print(f"  replay {point}: {'success' if ok else 'failure'}")
    print(f"{cx.unit_id} {cx.operator}: minimal failing λ on the ray to {cx.params} is {boundary.minimal}; "
          f"bracket ({boundary.succeeding} succeeds, {boundary.minimal} fails], {boundary.steps} replays")
    if model is not None:
        plan = Intervention(iv.unit, iv.operator, boundary.minimal).actions
        edge = replay(cx.env_id, cx.seed, plan).actions if cx.control_mode else plan  # the model sees it converted
        obs0, goal = corpus.replayed_start(cx, replay_for(cx))  # a⁺ in the set's own mode, not a plan
        q = score_candidates(model, cx.env_id, cx.seed, obs0, goal,
                             np.stack([cx.valid_actions_array(), edge]), images)
        print(f"{args.world_model}: q(a+) = {q[0]:.4f}, q(a- at the boundary) = {q[1]:.4f}")
        if args.save:
            if not fooled(violation(float(q[1]), float(q[0]), cx.threshold, cx.mode)):
                print(f"not saved: {args.world_model} does not prefer the boundary λ {boundary.minimal}, so it is "
                      "no false success of it")
                return EXIT_OK
            rollout = replay_for(cx)(cx.env_id, cx.seed, edge)
            found = corpus.shrunk(cx, edge, rollout, q[0], q[1], model, boundary.minimal, source_actions=plan)
            _print_saved(found, args.counterexample)
    return EXIT_OK


def _print_saved(cx: corpus.Counterexample, source: str) -> None:
    """Save a further-shrunk counterexample beside the one it came from, and say what happened."""
    path, written = corpus.save(cx, Path(source).parent)
    print(f"saved {path} (size {cx.size:.4g})" if written else
          f"not saved: {path} already holds a counterexample as small or smaller")


def _counterexample_images(cx: corpus.Counterexample, model: LoadedModel,
                           set_path: str | None) -> corpus.Images | None:
    """An image model's start images of the counterexample: from --set, else the set it was found on."""
    return corpus.start_images_of(cx, model, load(set_path, verify=False) if set_path else None)


def _shrink_planner_counterexample(cx: corpus.Counterexample, args: argparse.Namespace) -> int:
    """Shrink a planner's counterexample further toward a⁺ (the model decides what is still preferred)."""
    from worldmodel_audit.search.plan_shrink import describe_changes, shrink_plan

    spec = args.world_model
    model, replay = _load_declared(args), replay_for(cx)
    images = _counterexample_images(cx, model, args.set)
    (obs0, goal), valid = corpus.replayed_start(cx, replay), cx.valid_actions_array()
    q_valid = float(score_candidates(model, cx.env_id, cx.seed, obs0, goal, valid[None], images)[0])

    def preferred(plan: np.ndarray) -> bool:
        return bool(planner_fooled(float(score_candidates(model, cx.env_id, cx.seed, obs0, goal, plan[None],
                                                          images)[0]), q_valid))

    def fails(plan: np.ndarray) -> bool:
        rollout = replay(cx.env_id, cx.seed, plan)
        if not same_start(rollout, cx.init_state_sha256, cx.goal):
            raise AuditError(f"{cx.test_id}: unverified: the replay did not begin at its recorded start on this "
                             f"machine (beyond the start tolerance {D.START_ATOL:g}); it cannot be shrunk here")
        return not rollout.succeeded

    if not (preferred(cx.actions_array()) and fails(cx.actions_array())):
        raise AuditError(f"{cx.test_id}: {spec} no longer prefers it, or the simulator no longer fails it")
    shrunk = shrink_plan(valid, cx.actions_array(), preferred, fails, budget=4 * D.PLAN_SHRINK_BUDGET)
    print(f"{cx.unit_id} {cx.operator}: alpha {shrunk.alpha:.3f}, {len(shrunk.changed_steps)} changed steps "
          f"(L-inf {shrunk.linf:.3f}, L2 {shrunk.l2:.3f}), {shrunk.sim_calls} replays"
          f"{'' if shrunk.minimal else ', budget spent before it was minimal'}")
    names = action_names(get_task(cx.env_id), cx.control_mode, valid.shape[-1])
    for line in describe_changes(valid, shrunk.actions_array(), names):
        print(f"  {line}")
    if args.save:
        plan = shrunk.actions_array()
        q_plan = float(score_candidates(model, cx.env_id, cx.seed, obs0, goal, plan[None], images)[0])
        record = {k: v for k, v in shrunk.to_json().items() if k != "actions"}
        _print_saved(corpus.shrunk(cx, plan, replay(cx.env_id, cx.seed, plan), q_valid, q_plan, model,
                                   extra={"shrunk": record}), args.counterexample)
    return EXIT_OK


def _cmd_corpus(args: argparse.Namespace) -> int:
    if args.corpus_command == "list":
        for cx in corpus.load_all(args.corpus):
            print(f"{cx.test_id}  q(a+) {cx.score_valid:.4f}  q(a-) {cx.score_invalid:.4f}  model {cx.model['spec']}")
        return EXIT_OK
    if args.corpus_command == "gather":
        _outputs(args, folders=("into",))
        found, kept = corpus.gather(args.sources, args.into)
        print(f"gathered {found} counterexample(s) from {len(args.sources)} folder(s): wrote {kept} into "
              f"{args.into}, which holds {len(corpus.load_all(args.into))} (one per model, unit and operator, the "
              "smallest)")
        return EXIT_OK
    out, added = corpus.merge(args.corpus, args.set, args.out)
    print(f"added {added} counterexample branch(es) as split `found` units; wrote {out}")
    return EXIT_OK


def _cmd_init(args: argparse.Namespace) -> int:
    from worldmodel_audit.starter import ADAPTER, write_starter

    written, snippet, settings = write_starter(args.dir)
    print("wrote " + ", ".join(str(path) for path in written))
    if snippet:
        print(f"\n{settings} exists and was left as it is; pytest reads its settings from it, so add these to it "
              f"(until then `pytest` does not audit the model):\n\n{snippet}")
    print(f"\nnext: put your model in {ADAPTER} (make() returns it), then run `pytest`: the built-in audit and "
          "tests/test_world_model.py, exit 0 when every bound holds, 1 when the model fails (the placeholder "
          "model fails)")
    return EXIT_OK


def _cmd_build(args: argparse.Namespace) -> int:
    config = BuildConfig(tasks=tuple(args.tasks), bases_per_task=args.bases_per_task, first_seed=args.first_seed,
                         random_failures_per_task=args.random_failures_per_task,
                         sim_backend=resolve_sim_backend(args.sim_backend), fragility_draws=args.fragility_draws)
    builder = Builder(config, args.out, workers=args.workers, executor=args.executor, address=args.ray_address,
                      num_envs=args.num_envs)
    out = _resumable(builder, "units")
    if out is None:
        return 130
    st = builder.stats

    print(summary_text(load(out)))
    print(f"\n{st.jobs_run} jobs run, {st.jobs_reused} reused; {st.steps} simulator steps in {st.seconds:.1f} s "
          f"({st.steps_per_second:.0f} steps/s, {args.workers} worker(s))")
    if args.obs:
        _print_added(add_observations(out, args.obs, args.workers, args.executor, args.ray_address))
    return EXIT_OK


def _cmd_add_observations(args: argparse.Namespace) -> int:
    _print_added(add_observations(args.set, args.obs, args.workers, args.executor, args.ray_address))
    return EXIT_OK


def _print_added(added: Added) -> None:
    what = f"wrote {added.rendered} start(s) (missing, damaged or not agreeing with a fresh render), kept " \
        f"{added.kept}" if added.rendered else \
        f"all {added.kept} start(s) already present and intact; nothing written (each agrees with a fresh render)"
    print(f"{added.obs_mode} observations of {added.label}: {what}; image files "
          f"{added.nbytes / 2**20:.1f} MiB ({added.seconds:.1f} s)")


def _layout_text(env_id: str, aset: AuditSet) -> str:
    """A task's Batch layout: the named slices of obs0, the goal and the action dimensions."""
    task, sim = get_task(env_id), simulator_for(env_id)
    parts = sim.observation_layout()
    width = max(stop for _, _, stop in parts)
    lines = [f"{env_id}  (horizon {task.horizon}, control {aset.control_mode_of(env_id)})",
             f"  obs0 float32[B, {width}]  (the reference models zero-pad it to the widest task's width)"]
    lines += [f"    [{lo:>2}:{hi:<2}] {name}" for name, lo, hi in parts]
    lines += [f"  goal float32[B, 3]  the initial position of {task.goal_body!r} (world frame, metres)",
              _actions_text(env_id, aset)]
    return "\n".join(lines)


def _actions_text(env_id: str, aset: AuditSet) -> str:
    """What a task's actions in the set are: the tasks' own end-effector deltas, or a converted set's."""
    task, bounds = get_task(env_id), aset.action_bounds(env_id)
    if bounds is None:
        return (f"  actions float32[B, {task.horizon}, {task.action_dim}]  in [-1, 1]: dx, dy, dz of the end-effector "
                "target (x 0.1 m, robot root frame), gripper (+1 open, -1 closed)")
    names, (low, high) = aset.action_names(env_id), bounds
    ranges = ", ".join(f"{n} [{lo:.3g}, {hi:.3g}]" for n, lo, hi in zip(names, low, high, strict=True))
    return f"  actions float32[B, {task.horizon}, {len(names)}]  ({aset.control_mode}): {ranges}"


def _cmd_show(args: argparse.Namespace) -> int:
    aset = load(args.set)
    if args.layout:
        print("\n\n".join(_layout_text(env_id, aset) for env_id in aset.env_ids))
        return EXIT_OK
    print(json.dumps(summary_json(aset), indent=1) if args.json else summary_text(aset))
    return EXIT_OK


def _mined_disagreement(mined: AuditSet) -> str | None:
    """Why a mined set's labels are not evidence (None: every mined branch replays as stored, from its recorded
    start): the `verify` replay of the mined branches and their seeds' positives, without the split and
    completeness checks, which are the build's (a set extended with a mined split keeps its own)."""
    seeds = {(b.env_id, b.seed) for b in mined.branches if b.split == MINED_SPLIT}
    branches = [b for b in mined.branches if b.split == MINED_SPLIT or
                (b.role == "positive" and (b.env_id, b.seed) in seeds)]
    manifest = {**mined.manifest, "build": {"sim_backend": mined.sim_backend}}
    tasks = [t for t in mined.env_ids if any(b.env_id == t for b in branches)]
    result = verify(AuditSet(mined.path, manifest, branches, mined.verified, tasks), fragility_draws=0)
    wrong = [p for p in result.problems if p["check"] in ("label", "start", "obs0", "goal")]
    if not wrong:
        return None
    first = wrong[0]
    return (f"{mined.label}: {len(wrong)} mined branch(es) do not replay as stored (first: {first['unit_id']} "
            f"{first.get('role', '')}: {first['detail']}); train only on labels the simulator gives")


def _cmd_verify(args: argparse.Namespace) -> int:
    aset = load(args.set, stamp_cache=None)  # every trajectory rehashed, whatever a stamp says
    start = time.perf_counter()
    result = verify(aset, workers=args.workers, executor=args.executor, address=args.ray_address,
                    num_envs=args.num_envs, fragility_draws=args.fragility_draws)
    report = {"path": aset.label, "sim_backend": aset.sim_backend, **result.to_json(),
              "seconds": round(time.perf_counter() - start, 1)}
    if args.json:
        print(json.dumps(report, indent=1))
    else:
        print(f"{result.total} branches of {aset.label} replayed on {aset.sim_backend} physics in "
              f"{report['seconds']} s: {'every check holds' if result.ok else 'CHECKS FAIL'}")
        for line in summary_lines(result):
            print(line)
    return EXIT_OK if result.ok else EXIT_FAIL


def _cmd_convert(args: argparse.Namespace) -> int:
    aset, start = load(args.set), time.perf_counter()
    out, _ = convert(aset, args.control_mode, args.out, workers=args.workers, executor=args.executor,
                     address=args.ray_address)
    converted = load(out)
    record = converted.manifest["conversion"]
    if args.json:
        print(json.dumps({"path": converted.label, "seconds": round(time.perf_counter() - start, 1), **record},
                         indent=1))
        return EXIT_OK
    b = record["branches"]
    print(f"converted {aset.label} to {args.control_mode} in {time.perf_counter() - start:.1f} s: kept {b['kept']} "
          f"of {b['replayed']} branches ({b['kept'] / b['replayed']:.1%}), labels agree {b['label_agreement']:.1%}, "
          f"kept trajectories within {b['trajectory_atol']:g} of the source's: {b['within_tolerance']} "
          f"({b['bitwise']} bitwise)")
    for group, row in record["per_family"].items():
        print(f"  {group:<26} kept {row['kept']:>4}/{row['replayed']:<4} label agreement "
              f"{row['label_agreement']:.1%}  within tolerance {row['within_tolerance']}  bitwise {row['bitwise']}")
    print(f"\nwrote {out}\n\n{summary_text(converted)}")
    return EXIT_OK


COMMANDS = {"build": _cmd_build, "show": _cmd_show, "verify": _cmd_verify, "audit": _cmd_audit,
            "replay": _cmd_replay, "train": _cmd_train, "reproduce": _cmd_reproduce, "select": _cmd_select,
            "search": _cmd_search, "attack": _cmd_attack, "render": _cmd_render, "shrink": _cmd_shrink,
            "mine": _cmd_mine, "init": _cmd_init,
            "corpus": _cmd_corpus, "add-observations": _cmd_add_observations, "convert": _cmd_convert}


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except AuditError as exc:
        print(f"wmaudit {args.command}: error: {with_hint(str(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # the machine refused (disk full, permissions): one line too, not a traceback
        print(f"wmaudit {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
