"""Verification stamps: a set's trajectory files are hashed in full once, then recognised by stat or file hash.

A stamp records, per HDF5 file, its size, mtime, inode and sha256 at the moment every trajectory in it matched
its data hash. A later load trusts a file whose stat is unchanged, or whose bytes still hash the same (an
unchanged copy); any other file is verified again. Stamps live in the cache folder, keyed by content hash, sealed
with the user's HMAC (`fileio.seal`): a stamp sealed under another key (forged, shared, restored) is no stamp.
"""

from __future__ import annotations

import json
import warnings
from pathlib import Path
from typing import Any

from worldmodel_audit.core.fileio import seal, sealed, sha256_file, write_json

STAMP_DIR = "verified"


def _stat(path: Path) -> dict[str, int]:
    st = path.stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "ino": st.st_ino}


def stamp_path(cache_dir: Path, content_hash: str) -> Path:
    return cache_dir / STAMP_DIR / f"{content_hash}.json"


def read(cache_dir: Path | None, content_hash: str) -> dict[str, Any]:
    """The stamp's per-file records ({} when there is none or it is unreadable)."""
    if cache_dir is None:
        return {}
    try:
        doc = json.loads(stamp_path(cache_dir, content_hash).read_text())
        files = doc["files"] if isinstance(doc, dict) and isinstance(doc.get("files"), dict) else {}
        return files if sealed(_sealed_content(content_hash, files), doc.get("hmac")) else {}
    except (OSError, ValueError, KeyError, TypeError, RecursionError):
        return {}


def _sealed_content(content_hash: str, files: dict[str, Any]) -> bytes:
    """What a stamp's seal covers: the content hash and every file record."""
    return json.dumps([content_hash, files], sort_keys=True, separators=(",", ":")).encode()


def already_verified(path: Path, record: Any) -> bool:
    """The file is the one a stamp verified: same stat, or (after a copy or touch) the same bytes."""
    if not isinstance(record, dict):
        return False
    try:
        if all(record.get(k) == v for k, v in _stat(path).items()):
            return True
        return record.get("sha256") == sha256_file(path)
    except OSError:
        return False


def record(path: Path) -> dict[str, Any]:
    """What a stamp keeps of a file that was just verified."""
    return {**_stat(path), "sha256": sha256_file(path)}


def write(cache_dir: Path | None, content_hash: str, files: dict[str, Any]) -> None:
    """Save a stamp; an unusable cache folder only costs a full verification next time (one warning)."""
    if cache_dir is None:
        return
    try:
        write_json(stamp_path(cache_dir, content_hash), {"content_hash": content_hash, "files": files,
                                                         "hmac": seal(_sealed_content(content_hash, files))})
    except OSError as exc:
        warnings.warn(f"worldmodel-audit: cannot write a verification stamp in {cache_dir} ({exc}); "
                      "every load will verify the whole set", RuntimeWarning, stacklevel=3)

