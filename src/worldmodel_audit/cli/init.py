"""`wmaudit init`: write a starter audit suite for one's own model."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK


def register(sub: arg.Subcommands) -> None:
    """`wmaudit init`: the folder to write into."""
    p = sub.add_parser("init", help="write a starter audit suite for your own model into this folder: a "
                                    "model adapter, conftest.py, a first test and the pytest settings")
    p.add_argument("--dir", default=".", help="the folder to write into (default: the working directory)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Write the starter suite and say what is next."""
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
