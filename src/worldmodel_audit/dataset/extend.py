"""Writing a set extended with new units (merged counterexamples, mined planner picks): every existing branch kept
as it is, the new ones appended, the Table II summary recomputed, and the whole set written atomically."""

from __future__ import annotations

import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import writing
from worldmodel_audit.dataset.summary import summarize

Item = tuple[dict[str, Any], Mapping[str, np.ndarray]]  # (episode meta, trajectory arrays)


def extend(aset: fmt.AuditSet, new: Mapping[str, list[Item]], out: str | os.PathLike,
           record: Mapping[str, Any] | None = None) -> Path:
    """Write `aset` plus the `new` items (env id -> items, episode ids assigned here) to `out`; `record` adds
    manifest entries (content only: no machine paths, they would change the content hash)."""
    tasks = {}
    for env_id in aset.env_ids:
        doc = json.loads((aset.path / aset.manifest["files"][env_id]["json"]).read_text())
        doc.pop("episodes", None)
        items: list[Item] = [(dict(b.meta), b.arrays) for b in aset.branches if b.env_id == env_id]
        for meta, arrays in new.get(env_id, []):
            items.append(({**meta, "episode_id": len(items)}, arrays))
        tasks[env_id] = (doc, items)
    manifest = {k: v for k, v in aset.manifest.items() if k not in ("files", "content_hash", "schema")}
    metas = [m for _, items in tasks.values() for m, _ in items]
    manifest.update(summarize(metas, aset.manifest.get("excluded", [])))
    manifest.update(record or {})
    return writing.write(out, manifest, tasks, observations_from=aset.path)  # the start images come along
