"""Table II-like summaries of an audit set, as text and as JSON."""

from __future__ import annotations

import json
from collections import Counter
from typing import Any

from worldmodel_audit.dataset.format import OPTIONAL_SPLITS, SPLITS, AuditSet


def summarize(episodes: list[dict], excluded: list[dict]) -> dict[str, Any]:
    """Table II-like counts from episode entries and exclusion records."""
    positives = [e for e in episodes if e["role"] == "positive"]
    negatives = [e for e in episodes if e["role"] == "negative"]
    randoms = [e for e in episodes if e["role"] == "random_failure"]
    # `found` and `mined` are listed only where present, so built sets hash as before.
    splits = [s for s in SPLITS if s not in OPTIONAL_SPLITS or any(e["split"] == s for e in episodes)]
    per_task: dict[str, dict[str, Any]] = {}
    for e in episodes:
        env_id = e["unit_id"].rsplit("-seed", 1)[0]
        row = per_task.setdefault(env_id, {"bases": 0, "negatives": 0, "random_failures": 0})
        row[{"positive": "bases", "negative": "negatives", "random_failure": "random_failures"}[e["role"]]] += 1
    excluded = sorted(excluded, key=lambda x: (x["env_id"], x["seed"], x["operator"] or "", json.dumps(x["params"])))
    return {
        "counts": {"bases": len(positives), "negatives": len(negatives), "random_failures": len(randoms)},
        "per_task": per_task,
        "per_family": dict(sorted(Counter(e["family"] for e in negatives).items())),
        "per_operator": dict(sorted(Counter(e["operator"] for e in negatives).items())),
        "splits": {s: sum(e["split"] == s for e in positives) for s in splits},
        "negatives_per_split": {s: sum(e["split"] == s for e in negatives) for s in splits},
        "exclusions": dict(sorted(Counter(x["reason"] for x in excluded).items())),
        "excluded": excluded,
    }


def summary_json(aset: AuditSet) -> dict[str, Any]:
    """Counts recomputed from the loaded episodes; exclusions from the build record; a mined set's `mined` counts."""
    counts = summarize([b.meta for b in aset.branches], aset.manifest.get("excluded", []))
    counts.pop("excluded")
    mined = mined_counts(aset)
    return {"path": aset.label, "content_hash": aset.content_hash, **counts, **({"mined": mined} if mined else {}),
            "sim_backend": aset.sim_backend, "control_mode": control_mode_text(aset)}


def mined_counts(aset: AuditSet) -> dict[str, int] | None:
    """Where a mined set's units come from (None for a set without mined labels): each fresh base's expert a⁺ is a
    unit, each succeeding label a unit of its own, each failing label a negative of its base's unit."""
    labels = [b for b in aset.branches if "mined" in b.meta]
    if not labels:
        return None
    succeeding = sum(b.role == "positive" for b in labels)
    fresh = sum(b.role == "positive" and "mined" not in b.meta for b in aset.branches)
    return {"fresh_bases": fresh, "succeeding_labels": succeeding, "failing_labels": len(labels) - succeeding}


def control_mode_text(aset: AuditSet) -> str:
    """The set's control mode, and where a conversion came from."""
    modes = sorted({aset.control_mode_of(t) for t in aset.env_ids})
    conversion = aset.manifest.get("conversion")
    return ", ".join(modes) + (f" (converted from {conversion['source']['content_hash'][:16]})" if conversion else "")


def _short(env_id: str) -> str:
    return env_id.removesuffix("-v1")


def summary_text(aset: AuditSet) -> str:
    s = summary_json(aset)
    c, sp, nsp = s["counts"], s["splits"], s["negatives_per_split"]
    per_task = s["per_task"]
    bases = sorted({r["bases"] for r in per_task.values()})
    excl = ", ".join(f"{k} {v}" for k, v in s["exclusions"].items()) or "none"
    mined = s.get("mined")
    rows = [
        ("Tasks", str(len(per_task)), ", ".join(_short(t) for t in per_task)),
        ("Valid bases", str(c["bases"]), f"{'/'.join(map(str, bases))} per task") if not mined else
        ("Units", str(c["bases"]), f"{mined['fresh_bases']} fresh bases (expert a+) + {mined['succeeding_labels']} "
                                   "succeeding labels (a unit each)"),
        ("Paired invalid branches", str(c["negatives"]),
         "simulator-failed" if not mined else "failing labels (negatives of their base's unit)"),
        ("Random failures", str(c["random_failures"]), "train-only"),
        ("Unit splits", "/".join(str(v) for v in sp.values()), "/".join(sp)),
        ("Invalid split branches", "/".join(str(v) for v in nsp.values()), "/".join(nsp)),
        ("Excluded", str(sum(s["exclusions"].values())), excl),
    ]
    width = max(len(r[0]) for r in rows)
    lines = [f"Audit set {s['path']}", f"content hash {s['content_hash']}  (physics: {s['sim_backend']})",
             f"control mode {s['control_mode']}", ""]
    lines += [f"{name:<{width}}  {count:>9}  {note}" for name, count, note in rows]
    lines += ["", "Paired negatives per family:"]
    lines += [f"  {fam:<26} {n:>5}" for fam, n in s["per_family"].items()]
    lines += ["", f"Per task ({'units' if mined else 'bases'} / negatives / random failures):"]
    lines += [f"  {t:<14} {r['bases']:>4} / {r['negatives']:>4} / {r['random_failures']:>4}"
              for t, r in per_task.items()]
    return "\n".join(lines)
