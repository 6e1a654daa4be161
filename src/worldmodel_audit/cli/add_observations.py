"""`wmaudit add-observations`: render each base's start images into a set."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.dataset.add_observations import Added, add_observations


def register(sub: arg.Subcommands) -> None:
    """`wmaudit add-observations`: the set, the image mode, the workers."""
    p = sub.add_parser("add-observations", help="render each base's sensor camera images at reset(seed) into a set "
                                                "(idempotent; the content hash is unchanged)")
    arg.set_arg(p, "the set to add them to")
    p.add_argument("--obs", default=D.OBS_MODES[0], choices=D.OBS_MODES,
                   help="rgb (default), or rgbd: rgb and depth")
    arg.workers_arg(p, "rendering processes (one env each)")
    arg.executor_args(p)
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Render the missing or damaged start images into the set."""
    print_added(add_observations(args.set, args.obs, args.workers, args.executor, args.ray_address))
    return EXIT_OK


def print_added(added: Added) -> None:
    """What rendering wrote or kept, its size and time."""
    what = f"wrote {added.rendered} start(s) (missing, damaged or not agreeing with a fresh render), kept " \
        f"{added.kept}" if added.rendered else \
        f"all {added.kept} start(s) already present and intact; nothing written (each agrees with a fresh render)"
    print(f"{added.obs_mode} observations of {added.label}: {what}; image files "
          f"{added.nbytes / 2**20:.1f} MiB ({added.seconds:.1f} s)")
