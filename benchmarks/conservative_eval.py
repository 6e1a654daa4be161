"""Median q(a⁺) per split and task of one or more models (the conservative regime's calibration figures).

    .venv/bin/python benchmarks/conservative_eval.py reference:rssm-lite-pairwise-rank CKPT ...
"""

from __future__ import annotations

import sys

import numpy as np

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models.scoring import score_branches
from worldmodel_audit.models.spec import load_model


def q_valid(spec: str, aset: fmt.AuditSet) -> dict[str, dict[str, float]]:
    """Median score of a⁺, and the share of a⁺ below 0.5, per split and task."""
    model = load_model(spec)
    out: dict[str, dict[str, float]] = {}
    for split in ("train", "val", "test"):
        branches = [b for b in aset.branches if b.split == split and b.role == "positive"]
        scores = score_branches(model, branches)
        for task in aset.env_ids:
            s = scores[[b.env_id == task for b in branches]]
            out[f"{split} {task}"] = {"median": float(np.median(s)), "below_0.5": float(np.mean(s < 0.5)),
                                      "n": len(s)}
    return out


def main() -> None:
    aset = fmt.load(fmt.REFERENCE_SET, verify=False)
    for spec in sys.argv[1:]:
        print(f"## {spec}")
        for key, v in q_valid(spec, aset).items():
            print(f"{key}: median q(a+) {v['median']:.3f}, below 0.5 {v['below_0.5']:.3f} (n={v['n']})")


if __name__ == "__main__":
    main()
