"""Atomic file output: every file the project writes goes to a temp file beside it, then is renamed into place."""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from worldmodel_audit.errors import AuditError


def temp_path(path: Path) -> Path:
    """A hidden, unique sibling of `path` that keeps its suffix (some writers pick the format by suffix)."""
    return path.with_name(f".{path.stem}.{os.getpid()}.{time.monotonic_ns()}.tmp{path.suffix}")


def check_output_file(path: str | os.PathLike) -> Path:
    """Refuse, before any work, an output file path that is a folder or lies under a file."""
    path = Path(path)
    if path.is_dir():
        raise AuditError(f"{path} is a folder; give a file name to write to")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise AuditError(f"{path}: {parent} is a file, not a folder")
            break
    return path


@contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yield a temp path to write; on success it is renamed onto `path`, on error removed (nothing half-written)."""
    path = check_output_file(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write a file atomically (temp file + rename), creating its folder."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | os.PathLike, text: str) -> Path:
    """Write a text file atomically (temp file + rename), creating its folder."""
    return write_bytes(path, text.encode())


def write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write strict JSON atomically; non-finite floats are refused."""
    return write_text(path, json.dumps(obj, indent=1, allow_nan=False) + "\n")


def json_safe(obj: Any) -> Any:
    """`obj` with every non-finite float as the string "inf", "-inf" or "nan": what strict JSON can hold of a score
    that is legitimately infinite (a planner objective) or malformed."""
    if isinstance(obj, float) and not math.isfinite(obj):
        return str(obj)
    if isinstance(obj, dict):
        return {k: json_safe(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [json_safe(v) for v in obj]
    return obj


def publish_new(path: str | os.PathLike, data: bytes) -> bool:
    """Create `path` with `data` atomically unless it exists; True when this call wrote it (first writer wins)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_path(path)
    try:
        tmp.write_bytes(data)
        os.link(tmp, path)  # atomic and never overwrites
        return True
    except FileExistsError:
        return False
    finally:
        tmp.unlink(missing_ok=True)


def sha256_file(path: str | os.PathLike) -> str:
    """sha256 of a file's bytes, read in 1 MiB chunks."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()
