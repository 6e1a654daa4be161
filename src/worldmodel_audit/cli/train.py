"""`wmaudit train`: train a reference world model on a set's train split."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from worldmodel_audit.cli import arguments as arg
from worldmodel_audit.cli.common import EXIT_FAIL, EXIT_OK
from worldmodel_audit.core import defaults as D
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.validation import check_seed
from worldmodel_audit.dataset.format import MINED_SPLIT, AuditSet, load
from worldmodel_audit.dataset.verify import verify


def register(sub: arg.Subcommands) -> None:
    """`wmaudit train`: the architecture and regime, mining, steps, the data and the checkpoint."""
    p = sub.add_parser("train", help="train a reference world model (GRU or RSSM-lite) on the set's train split")
    p.add_argument("--model", default=D.MODEL, choices=D.MODELS, help="architecture (default: %(default)s)")
    p.add_argument("--regime", default=D.REGIME, choices=D.TRAIN_REGIMES,
                   help="training regime (default: %(default)s); planner-adversarial mines planner picks on the "
                        "train units and retrains, for --rounds rounds")
    _adversarial_args(p)
    p.add_argument("--seed", type=int, default=0, help="training seed (default: 0)")
    p.add_argument("--steps", type=arg.positive_int, default=None, help="optimiser steps (default: the model's)")
    p.add_argument("--max-steps", type=arg.positive_int, default=D.CONSERVATIVE_MAX_STEPS,
                   help=f"{D.CONSERVATIVE_REGIME}: the cap on all steps; the regime stops earlier once no attack "
                        f"planner's pick beats a⁺ and fails in the simulator on more than {D.CONSERVATIVE_TARGET} of "
                        f"the checked train starts, each planned within its leave-one-out plan-prior ball, as a new "
                        f"start would be (default: %(default)s)")
    arg.set_arg(p)
    _data_args(p)
    p.add_argument("--out", required=True, help="checkpoint path (.safetensors)")
    p.set_defaults(handler=run)


def _shares(rates: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.3f}" for k, v in rates.items())


def _adversarial_args(p: argparse.ArgumentParser) -> None:
    """The planner-adversarial regime's mining rounds, planners, starts and output."""
    p.add_argument("--rounds", type=arg.positive_int, default=D.MINING_ROUNDS,
                   help="planner-adversarial: mining rounds (default: %(default)s)")
    p.add_argument("--mine-planners", default=",".join(D.MINING_PLANNERS),
                   help="planner-adversarial: comma-separated planners that attack the train units (default: "
                        "%(default)s)")
    p.add_argument("--mine-starts", default=",".join(D.MINING_STARTS),
                   help="planner-adversarial: comma-separated starts (default: %(default)s)")
    p.add_argument("--mined-out", default=None, metavar="DIR",
                   help="planner-adversarial: where the set with the mined split is written (default: OUT's name "
                        "with -mined)")


def _data_args(p: argparse.ArgumentParser) -> None:
    """What is left out of the training data, and the mined sets added to it."""
    p.add_argument("--holdout-operators", default="", help="comma-separated operators left out of training")
    p.add_argument("--mined", action="append", default=[], metavar="DIR",
                   help="also learn from a mined set (wmaudit mine: fresh starts labelled where the planners go); "
                        "repeatable. Each is refused if a mined branch shares a seed or start with a val/test unit "
                        "of --set (or any unit of an --exclude set), and replayed before training: a label that "
                        "does not replay refuses it (exit 1)")
    p.add_argument("--exclude", action="append", default=[], metavar="SET",
                   help="--mined: a set none of whose seeds or starts a mined set may hold (repeatable)")


def run(args: argparse.Namespace) -> int:
    """Train one model and save its checkpoint; exit 1 when a mined set's labels do not replay."""
    from worldmodel_audit.models import train as tr

    check_seed(args.seed)
    arg.outputs(args, files=("out",), folders=("mined_out",))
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
        trained = _train_with_mined(args, aset, cfg)
        if trained is None:
            return EXIT_FAIL
        result, extra = trained
    path = tr.save(result, args.out, extra)
    if result.stopping:
        last = result.stopping["checks"][-1]
        print(f"{'converged' if result.stopping['converged'] else 'NOT converged (max steps reached)'} after "
              f"{result.steps} steps; last check at step {last['step']}, share of checked train starts"
              f"{' (each within its held-out ball)' if result.stopping.get('held_out') else ''} where a "
              f"planner's pick beat a⁺ and failed in the simulator: {_shares(last['exploit'])} (beat a⁺: "
              f"{_shares(last['proxy'])})")
    print(f"{cfg.model} {cfg.regime} seed {cfg.seed}: {result.steps} steps in {result.seconds:.1f} s, "
          f"final loss {result.history[-1]['loss']:.4f}; open-loop rollout MSE on test positives "
          f"{tr.rollout_mse(result.model, aset):.4f}; wrote {path}")
    return EXIT_OK


def _train_with_mined(args: argparse.Namespace, aset: AuditSet, cfg: object) -> tuple[object, dict | None] | None:
    """Train on the set and the `--mined` sets, each checked and replayed first (None: one was refused, said)."""
    from worldmodel_audit.models import train as tr

    mined = [load(path) for path in args.mined]
    excluded = [load(path) for path in args.exclude]
    for m in mined:
        tr.check_mined(m, tr.layout_of(aset), (aset,), excluded)
    refused = next((line for m in mined if (line := _mined_disagreement(m))), None)
    if refused:
        print(f"wmaudit train: error: {refused}", file=sys.stderr)
        return None
    extra = {"mined_sets": [m.content_hash for m in mined]} if mined else None
    return tr.train(aset, cfg, mined=mined), extra


def _train_adversarial(args: argparse.Namespace, aset: AuditSet, cfg: object) -> tuple[object, dict]:
    """The mining loop of `wmaudit train --regime planner-adversarial`: the chosen round's model and its record."""
    from worldmodel_audit.engine.mining import MiningConfig, planner_adversarial, trained_record

    mined_out = args.mined_out or str(Path(args.out).with_suffix("")) + "-mined"
    mining = MiningConfig(args.rounds, tuple(arg.comma_names(args.mine_planners, "--mine-planners")),
                          tuple(arg.comma_names(args.mine_starts, "--mine-starts")), seed=args.seed)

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
