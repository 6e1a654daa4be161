"""The argument groups the subcommands share, defined once, and the helpers that read them."""

from __future__ import annotations

import argparse
from pathlib import Path

from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.fileio import check_writable_file, check_writable_folder
from worldmodel_audit.core.validation import name_list
from worldmodel_audit.dataset.format import REFERENCE_NAME
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import default_cache_dir
from worldmodel_audit.models.spec import ModelSpec, load_model, parse_model_args
from worldmodel_audit.planning.planners import all_planners

Subcommands = argparse._SubParsersAction  # what `add_subparsers` returns; each command module registers on it
SIMULATORS = "simulator processes (one env each)"
TRAINERS = "training processes (one torch thread each)"


def positive_int(text: str) -> int:
    """An argparse type: an int of at least 1."""
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError("must be at least 1")
    return value


def nonnegative_int(text: str) -> int:
    """An argparse type: an int of at least 0."""
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError("must be at least 0")
    return value


def num_envs_arg(p: argparse.ArgumentParser) -> None:
    """`--num-envs N`: parallel envs per simulator on the gpu backend."""
    p.add_argument("--num-envs", type=positive_int, default=None,
                   help=f"parallel envs per simulator on the gpu backend (default {D.GPU_ENVS}); "
                        "the cpu backend runs one")


def workers_arg(p: argparse.ArgumentParser, help: str = SIMULATORS, default: int = 1) -> None:
    """`--workers N`: how many processes run the command's jobs."""
    p.add_argument("--workers", type=positive_int, default=default, help=help)


def executor_args(p: argparse.ArgumentParser) -> None:
    """`--executor` and `--ray-address`: where the jobs run."""
    p.add_argument("--executor", default=D.EXECUTORS[0], choices=D.EXECUTORS,
                   help="local process pool (default) or Ray (a local instance of --workers CPUs, or --ray-address)")
    p.add_argument("--ray-address", default=None, help="an existing Ray cluster, e.g. auto or ray://host:10001")


def model_args(p: argparse.ArgumentParser, required: bool = True) -> None:
    """`--world-model SPEC`, its class and factory arguments, its declarations and `--timeout`."""
    p.add_argument("--world-model", required=required, metavar="SPEC",
                   help="model file (.pt .ts .pt2 .onnx .safetensors), module:factory, file.py:factory or "
                        "reference:<name>")
    p.add_argument("--world-model-class", default=None, metavar="MODULE:CLASS",
                   help="the torch class a state-dict model file's weights are loaded into")
    p.add_argument("--world-model-arg", action="append", default=[], metavar="KEY=VALUE",
                   help="keyword argument for the factory or class (repeatable; VALUE is JSON if it parses)")
    declared_args(p)


def declaration_args(p: argparse.ArgumentParser) -> None:
    """What a model file or code may not declare itself, declared here (no re-saving)."""
    p.add_argument("--world-model-score-kind", default=None, choices=("probability", "objective"),
                   help="what the scores are: success probabilities in [0, 1], or any real planner objective (a "
                        "predicted return, a negative distance); over the model's own declaration")
    p.add_argument("--world-model-tasks", default=None, metavar="ENV_ID,...",
                   help="comma-separated env ids the model supports (in task_index order); over its own")


def declared_args(p: argparse.ArgumentParser) -> None:
    """The model's declarations and `--timeout`: what every command that loads a model takes."""
    declaration_args(p)
    timeout_arg(p)


def timeout_arg(p: argparse.ArgumentParser) -> None:
    """`--timeout SECONDS` of one scoring call."""
    p.add_argument("--timeout", type=float, default=D.SCORING_TIMEOUT, metavar="SECONDS",
                   help="stop a scoring call of the model that takes longer than this (default: no limit)")


def gate_on_arg(p: argparse.ArgumentParser) -> None:
    """`--gate-on`: a gate compares its point estimate, or its interval's conservative end."""
    p.add_argument("--gate-on", default=D.GATE_ON, choices=D.GATE_ON_CHOICES,
                   help="compare each gate's point estimate with its bound, or its 95%% interval's conservative end "
                        "(upper for an at-most bound, lower for an at-least bound) (default: %(default)s)")


def fresh_seed_args(p: argparse.ArgumentParser, first_seed: int) -> None:
    """--tasks and --first-seed of a run over fresh seeds (`mine`, `starts`)."""
    p.add_argument("--tasks", nargs="+", default=list(D.TASKS), metavar="ENV_ID", help="tasks (default: all three)")
    p.add_argument("--first-seed", type=nonnegative_int, default=first_seed,
                   help="the first fresh seed (default: %(default)s); seeds of the shipped val/test units and of "
                        "--exclude sets are skipped")


def set_arg(p: argparse.ArgumentParser, help: str = "the audit set") -> None:
    """`--set SET`, the one way every subcommand names an audit set."""
    p.add_argument("--set", default=None, metavar="SET",
                   help=f"{help}: a set directory, or `{REFERENCE_NAME}` (default: the shipped reference set)")


def model_spec(args: argparse.Namespace) -> ModelSpec:
    """The model that `model_args` name, not loaded yet."""
    tasks = declared_tasks(args)
    return ModelSpec(args.world_model, args.world_model_class, tuple(parse_model_args(args.world_model_arg).items()),
                     args.timeout, args.world_model_score_kind, tasks)


def declared_tasks(args: argparse.Namespace) -> tuple[str, ...] | None:
    """`--world-model-tasks` as env ids (None: the model's own declaration)."""
    given = args.world_model_tasks
    return tuple(comma_names(given, "--world-model-tasks")) if given is not None else None


def load_declared(args: argparse.Namespace) -> LoadedModel:
    """`--world-model SPEC` of a command that takes no class or factory arguments (shrink, replay), declarations
    applied."""
    return load_model(args.world_model, timeout=getattr(args, "timeout", None), score_kind=args.world_model_score_kind,
                      tasks=declared_tasks(args))


def comma_names(text: str, flag: str) -> list[str]:
    """The names of a comma-separated option; one naming none is a usage error that lists what `flag` takes."""
    return name_list(text, flag, _choices(flag))


def _choices(flag: str) -> str:
    """What a comma-separated option takes, in words."""
    if flag.endswith(("planner", "planners", "--attack-train")):
        return f"{', '.join(all_planners())}, or module:factory"
    if flag.endswith("start") or flag.endswith("starts"):
        return ", ".join(D.STARTS)
    return "env ids, e.g. " + ", ".join(D.TASKS)


def outputs(args: argparse.Namespace, files: tuple[str, ...] = (), folders: tuple[str, ...] = ()) -> None:
    """Refuse, before any work, the output paths given (`--json`, `--corpus`, ...) that cannot be written."""
    for name in files:
        if getattr(args, name, None):
            check_writable_file(getattr(args, name), f"--{name.replace('_', '-')}")
    for name in folders:
        if getattr(args, name, None):
            check_writable_folder(getattr(args, name), f"--{name.replace('_', '-')}")


def cache_dir(args: argparse.Namespace) -> Path | None:
    """The score and attack cache, unless `--no-cache`."""
    return None if args.no_cache else default_cache_dir()
