"""Continue a planner-conservative checkpoint's conservative phase and print every check: the share of the checked
train starts where a planner's pick beats a⁺ (`proxy`) and where it beats a⁺ and fails in the simulator (`exploit`).

  python benchmarks/conservative_continue.py CHECKPOINT --steps 600 [--check-every 200] [--out OUT.safetensors]
      [--config cons_margin=3 ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import time

from worldmodel_audit.core.threads import one_torch_thread
from worldmodel_audit.dataset.format import REFERENCE_SET, load
from worldmodel_audit.models import checkpoint
from worldmodel_audit.models import train as tr


def overrides(pairs: list[str]) -> dict[str, float | bool]:
    """`FIELD=VALUE` pairs as TrainConfig keywords: numbers, or true/false (e.g. sim_check=false)."""
    fields = {f.name: f.type for f in dataclasses.fields(tr.TrainConfig)}
    out = {}
    for pair in pairs:
        name, _, value = pair.partition("=")
        if name not in fields:
            raise SystemExit(f"--config {pair}: TrainConfig has no field {name!r}")
        flags = {"true": True, "false": False}
        out[name] = flags[value.lower()] if value.lower() in flags else int(value) if value.isdigit() else float(value)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--steps", type=int, default=600, help="conservative steps (default: 600)")
    parser.add_argument("--check-every", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=None, help="where the continued checkpoint is written")
    parser.add_argument("--config", action="append", default=[], metavar="FIELD=VALUE",
                        help="a TrainConfig field, e.g. cons_margin=3 (repeatable)")
    args = parser.parse_args()
    aset = load(REFERENCE_SET)
    model = checkpoint.load(args.checkpoint)
    cfg = dataclasses.replace(tr.default_config("rssm-lite", "planner-conservative"), seed=args.seed, steps=0,
                              max_steps=args.steps, check_every=args.check_every, **overrides(args.config))
    start = time.perf_counter()
    with one_torch_thread():
        result = tr.continue_conservative(model, aset, cfg, progress=False)
    stopping = result.stopping
    print(f"{stopping['steps']} steps in {time.perf_counter() - start:.0f} s, converged {stopping['converged']}")
    for check in stopping["checks"]:
        shares = {k: f"{check['exploit'][k]:.3f} ({check['proxy'][k]:.2f})" for k in check["proxy"]}
        print(f"step {check['step']}: {check.get('replays', 0)} replays; exploit (proxy): {shares}")
    if args.out:
        tr.save(result, args.out)


if __name__ == "__main__":
    main()
