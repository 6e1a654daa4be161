"""`wmaudit render`: render a unit's branches (or a counterexample) side by side."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_OK, set_and_unit
from worldmodel_audit.present import render
from worldmodel_audit.store import corpus


def register(sub: arg.Subcommands) -> None:
    """`wmaudit render`: the unit or counterexample, its branches, and the output's size and pace."""
    p = sub.add_parser("render", help="render a unit's branches (or a counterexample) side by side")
    p.add_argument("target", metavar="UNIT_ID|CX.json", help="a unit of --set (e.g. StackCube-v1-seed0042), or a "
                                                               "counterexample JSON")
    arg.set_arg(p, "the set UNIT_ID belongs to")
    p.add_argument("--branch", default="all", help="positive, an operator name (beside the valid branch), or all")
    p.add_argument("--out", required=True, help="FILE.gif, FILE.mp4 (every --stride-th step) or FILE.png (filmstrip)")
    p.add_argument("--width", type=arg.positive_int, default=None, help="panel width in pixels (default: the camera's)")
    p.add_argument("--stride", type=arg.positive_int, default=1, help="render every N-th step (GIF/MP4)")
    p.add_argument("--fps", type=arg.positive_int, default=10, help="frames per second of a GIF or MP4 (default: 10)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Render the branches into one GIF, MP4 or PNG."""
    arg.outputs(args, files=("out",))
    if args.target.endswith(".json"):

        cx = corpus.read(args.target)
        env_id, seed, source = cx.env_id, cx.seed, cx
        branches = [("valid", cx.valid_actions_array()), (f"{cx.operator} {render.params_text(cx.params)}",
                                                          cx.actions_array())]
    else:
        source, unit = set_and_unit(args)
        env_id, seed = unit.env_id, unit.seed
        branches = render.branch_choices(unit, args.branch)
    out = render.render_to(args.out, env_id, seed, branches, source, args.width, args.stride, args.fps)
    print(f"rendered {len(branches)} branch(es) of {env_id} seed {seed} to {out}")
    return EXIT_OK
