"""Digest-keyed JSON cache entries: the one file format of the attack, closed-loop and oracle caches.

An entry is `{"key": digest, <field>: doc, "sha256": ...}` at `<folder>/<digest>.json`, where the digest hashes
everything the result depends on and the sha256 covers the digest and the doc together, so an entry that is
missing, damaged, edited or stale reads as None and is computed again.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from worldmodel_audit.dataset.format import canonical_json
from worldmodel_audit.fileio import write_json


def entry_path(folder: Path, key: Any) -> tuple[Path, str]:
    """Where the entry of `key` (any JSON value) lives in `folder`, and its digest."""
    digest = hashlib.sha256(canonical_json(key)).hexdigest()
    return Path(folder) / f"{digest}.json", digest


def _seal(digest: str, doc: Any) -> str:
    return hashlib.sha256(canonical_json([digest, doc])).hexdigest()


def read_entry(path: Path, digest: str, field: str) -> Any | None:
    """The doc stored under `field` when the entry's digest and seal match, else None."""
    try:
        entry = json.loads(Path(path).read_text())
        if entry["key"] == digest and entry["sha256"] == _seal(digest, entry[field]):
            return entry[field]
    except (OSError, ValueError, TypeError, KeyError, RecursionError):
        pass
    return None


def write_entry(path: Path, digest: str, field: str, doc: Any) -> None:
    """Store `doc` under `field`, sealed, atomically."""
    write_json(path, {"key": digest, field: doc, "sha256": _seal(digest, doc)})
