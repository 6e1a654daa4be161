"""`wmaudit corpus merge|gather|list`: manage a counterexample corpus."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.store import corpus


def register(sub: arg.Subcommands) -> None:
    """`wmaudit corpus merge|gather|list`, each with its own arguments and handler."""
    co = sub.add_parser("corpus", help="manage a counterexample corpus")
    co_sub = co.add_subparsers(dest="corpus_command", required=True)
    cm = co_sub.add_parser("merge", help="add a corpus's counterexamples to an audit set as split `found` units")
    cm.add_argument("corpus", help="corpus folder")
    cm.add_argument("--set", required=True, metavar="SET", help="the audit set to extend (`reference` for the "
                                                                 "shipped one, with --out)")
    cm.add_argument("--out", default=None, help="write the extended set here (default: replace SET in place)")
    cm.set_defaults(handler=_merge)
    cg = co_sub.add_parser("gather", help="gather corpus folders into one, keeping the smallest counterexample "
                                          "of each (unit, operator or planner)")
    cg.add_argument("sources", nargs="+", metavar="CORPUS", help="corpus folders")
    cg.add_argument("--into", required=True, metavar="CORPUS", help="the corpus folder to gather them into")
    cg.set_defaults(handler=_gather)
    cl = co_sub.add_parser("list", help="print a corpus's counterexamples")
    cl.add_argument("corpus", nargs="?", default=str(D.CORPUS_DIR), help="corpus folder (default: %(default)s)")
    cl.set_defaults(handler=_list)


def _merge(args: argparse.Namespace) -> int:
    """Add the corpus's counterexamples to the set as split `found` units."""
    out, added = corpus.merge(args.corpus, args.set, args.out)
    print(f"added {added} counterexample branch(es) as split `found` units; wrote {out}")
    return EXIT_OK


def _gather(args: argparse.Namespace) -> int:
    """Gather the corpus folders into one, the smallest counterexample of each kept."""
    arg.outputs(args, folders=("into",))
    found, kept = corpus.gather(args.sources, args.into)
    print(f"gathered {found} counterexample(s) from {len(args.sources)} folder(s): wrote {kept} into "
          f"{args.into}, which holds {len(corpus.load_all(args.into))} (one per model, unit and operator, the "
          "smallest)")
    return EXIT_OK


def _list(args: argparse.Namespace) -> int:
    """One line per counterexample of the corpus."""
    for cx in corpus.load_all(args.corpus):
        print(f"{cx.test_id}  q(a+) {cx.score_valid:.4f}  q(a-) {cx.score_invalid:.4f}  model {cx.model['spec']}")
    return EXIT_OK
