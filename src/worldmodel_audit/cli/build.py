"""`wmaudit build`: build a simulator-verified audit set (resumable)."""

from __future__ import annotations

import argparse

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.add_observations import print_added
from worldmodel_audit.cli.common import EXIT_INTERRUPTED, EXIT_OK, _resumable
from worldmodel_audit.core import defaults as D
from worldmodel_audit.dataset.add_observations import add_observations
from worldmodel_audit.dataset.build import BuildConfig, Builder
from worldmodel_audit.dataset.format import load
from worldmodel_audit.dataset.summary import summary_text
from worldmodel_audit.sim.simulator import resolve_sim_backend


def register(sub: arg.Subcommands) -> None:
    """`wmaudit build`: the tasks, bases, seeds, physics, output and workers."""
    p = sub.add_parser("build", help="build a simulator-verified audit set (resumable)")
    p.add_argument("--tasks", nargs="+", default=list(D.TASKS), metavar="ENV_ID",
                   help="tasks to build (default: %(default)s)")
    p.add_argument("--bases-per-task", type=arg.positive_int, default=D.BASES_PER_TASK,
                   help="admitted base units per task (default: %(default)s)")
    p.add_argument("--first-seed", type=int, default=0, help="first environment seed tried (default: 0)")
    p.add_argument("--random-failures-per-task", type=int, default=None,
                   help="train-only random failures per task (default: one per base)")
    arg.workers_arg(p)
    p.add_argument("--fragility-draws", type=arg.nonnegative_int, default=D.FRAGILITY_DRAWS,
                   help="replays of each admitted branch from its start moved by a few ulps; a branch whose label "
                        f"flips is excluded as B_fragile (default {D.FRAGILITY_DRAWS}; 0: no check, recorded)")
    p.add_argument("--sim-backend", default=D.SIM_BACKEND, choices=D.SIM_BACKENDS,
                   help="physics backend (default cpu, the reference set's; auto uses the GPU where present)")
    p.add_argument("--out", default="audit-set", help="output directory (default: ./audit-set)")
    arg.executor_args(p)
    arg.num_envs_arg(p)
    p.add_argument("--obs", default=None, choices=D.OBS_MODES,
                   help="also render each base's sensor camera images at reset(seed) (rgb, or rgbd with depth)")
    p.set_defaults(handler=run)


def run(args: argparse.Namespace) -> int:
    """Build (or resume) the set, print its counts and the run's cost; exit 130 on Ctrl-C."""
    config = BuildConfig(tasks=tuple(args.tasks), bases_per_task=args.bases_per_task, first_seed=args.first_seed,
                         random_failures_per_task=args.random_failures_per_task,
                         sim_backend=resolve_sim_backend(args.sim_backend), fragility_draws=args.fragility_draws)
    builder = Builder(config, args.out, workers=args.workers, executor=args.executor, address=args.ray_address,
                      num_envs=args.num_envs)
    out = _resumable(builder, "units")
    if out is None:
        return EXIT_INTERRUPTED
    st = builder.stats

    print(summary_text(load(out)))
    print(f"\n{st.jobs_run} jobs run, {st.jobs_reused} reused; {st.steps} simulator steps in {st.seconds:.1f} s "
          f"({st.steps_per_second:.0f} steps/s, {args.workers} worker(s))")
    if args.obs:
        print_added(add_observations(out, args.obs, args.workers, args.executor, args.ray_address))
    return EXIT_OK
