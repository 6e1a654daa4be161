"""`wmaudit`: build, show, verify and replay audit sets; audit world models on them."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence

from worldmodel_audit.cli import (
    add_observations,
    attack,
    audit,
    build,
    convert,
    corpus,
    init,
    mine,
    render,
    replay,
    reproduce,
    search,
    select,
    show,
    shrink,
    starts,
    train,
    verify,
)
from worldmodel_audit.cli.common import EXIT_USAGE
from worldmodel_audit.core.errors import AuditError, with_hint
from worldmodel_audit.core.version import __version__

# In the order `wmaudit --help` lists them.
COMMANDS = (build, add_observations, show, verify, convert, audit, train, reproduce, select, search, attack, mine,
            starts, shrink, corpus, init, render, replay)


def build_parser() -> argparse.ArgumentParser:
    """The parser of `wmaudit`: each command module registers its subcommand (and its handler)."""
    p = argparse.ArgumentParser(prog="wmaudit", description=__doc__)
    p.add_argument("--version", action="version", version=f"wmaudit (worldmodel-audit) {__version__}")
    sub = p.add_subparsers(dest="command", required=True)
    for command in COMMANDS:
        command.register(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the subcommand `argv` names; an `AuditError` or a refusal of the machine is one line and exit 2."""
    args = build_parser().parse_args(argv)
    try:
        return args.handler(args)
    except AuditError as exc:
        print(f"wmaudit {args.command}: error: {with_hint(str(exc))}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # the machine refused (disk full, permissions): one line too, not a traceback
        print(f"wmaudit {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USAGE
