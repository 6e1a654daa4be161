"""Digest-keyed JSON cache entries: the one file format of the attack, closed-loop and oracle caches.

An entry is `{"key": digest, <field>: doc, "hmac": ...}` at `<folder>/<digest>.json`, where the digest hashes
everything the result depends on and the HMAC (`fileio.seal`, under the user's key outside the cache) covers the
digest and the doc together, so an entry that is missing, damaged, edited, stale, or sealed by anyone without that
key (a forged, shared or restored cache) reads as None and is computed again.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

from worldmodel_audit.core.fileio import seal, sealed, write_json
from worldmodel_audit.dataset.format import canonical_json


def entry_path(folder: Path, key: Any) -> tuple[Path, str]:
    """Where the entry of `key` (any JSON value) lives in `folder`, and its digest."""
    digest = hashlib.sha256(canonical_json(key)).hexdigest()
    return Path(folder) / f"{digest}.json", digest


def read_entry(path: Path, digest: str, field: str) -> Any | None:
    """The doc stored under `field` when the entry's digest and seal match, else None."""
    try:
        entry = json.loads(Path(path).read_text())
        if entry["key"] == digest and sealed(canonical_json([digest, entry[field]]), entry["hmac"]):
            return entry[field]
    except (OSError, ValueError, TypeError, KeyError, RecursionError):
        pass
    return None


def write_entry(path: Path, digest: str, field: str, doc: Any) -> None:
    """Store `doc` under `field`, sealed, atomically."""
    write_json(path, {"key": digest, field: doc, "hmac": seal(canonical_json([digest, doc]))})
