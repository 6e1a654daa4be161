"""What several subcommands share: the exit codes, resuming, the one replay seam, the unit or counterexample named."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import AuditSet, ContrastUnit, load
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.sim.replay import replay_for as replay_for
from worldmodel_audit.store import corpus

EXIT_OK, EXIT_FAIL, EXIT_USAGE, EXIT_INTERRUPTED = 0, 1, 2, 130  # 130: Ctrl-C, finished work kept
# `replay` and `shrink` call `common.replay_for`, so a test stands a simulator in for them by patching it here.


def _resumable(runner: Any, what: str) -> Any:
    """`runner.run()`; on Ctrl-C, say where its finished `what` are kept and return None (the caller exits 130)."""
    try:
        return runner.run()
    except KeyboardInterrupt:
        print(f"\ninterrupted: finished {what} are kept in {runner.partial}; re-run the same command to resume",
              file=sys.stderr)
        return None


def set_and_unit(args: argparse.Namespace) -> tuple[AuditSet, ContrastUnit]:
    """The set and the unit that `UNIT_ID --set SET` name (render, replay)."""
    aset = load(args.set)
    unit = aset.units.get(args.target)
    if unit is None:
        hint = " (the set is named with --set SET)" if Path(args.target).exists() else ""
        raise AuditError(f"{aset.label} has no unit {args.target!r}{hint}")
    return aset, unit


def counterexample_images(cx: corpus.Counterexample, model: LoadedModel,
                           set_path: str | None) -> corpus.Images | None:
    """An image model's start images of the counterexample: from --set, else the set it was found on."""
    return corpus.start_images_of(cx, model, load(set_path, verify=False) if set_path else None)


def scoring_model(cx: corpus.Counterexample,
                  args: argparse.Namespace) -> tuple[LoadedModel | None, corpus.Images | None]:
    """`--world-model` of replay or shrink, loaded, and its start images of `cx` (both None without one)."""
    model = arg.load_declared(args) if args.world_model else None
    return model, (counterexample_images(cx, model, args.set) if model is not None else None)
