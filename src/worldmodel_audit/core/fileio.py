"""File output: every file the project writes goes to a temp file beside it, then is renamed into place; an output
that one process writes is locked against every other; temp files of killed writers are found and removed."""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import hmac
import json
import math
import os
import re
import stat
import tempfile
import time
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from worldmodel_audit.core.defaults import KEY_BYTES, key_path
from worldmodel_audit.core.errors import AuditError


def temp_path(path: Path) -> Path:
    """A hidden, unique sibling of `path` that keeps its suffix (some writers pick the format by suffix)."""
    return path.with_name(f".{path.stem}.{os.getpid()}.{time.monotonic_ns()}.tmp{path.suffix}")


TEMP_FILE = re.compile(r"\..+\.(?P<pid>\d+)\.\d+\.tmp(\.[^./]+)?")  # what `temp_path` names


def process_alive(pid: int) -> bool:
    """A process with this id runs (one we may not signal counts as running)."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def remove_stale_temp_files(folder: Path) -> None:
    """Remove the temp files (`temp_path`) that killed writers left in `folder` (their process no longer runs)."""
    try:
        entries = list(folder.iterdir())
    except OSError:
        return
    for entry in entries:
        found = TEMP_FILE.fullmatch(entry.name)
        if found and entry.is_file() and not process_alive(int(found["pid"])):
            entry.unlink(missing_ok=True)


PACKAGE = Path(__file__).resolve().parents[1]  # the installed worldmodel_audit package: its code and its shipped data


def check_not_package_data(out: str | os.PathLike, what: str = "", holds: Path | None = None) -> None:
    """Refuse an output that lies in the installed package (its code, the shipped set, the reference checkpoints),
    by any path; with `holds`, also one that holds that folder (a set output replaces its whole folder)."""
    target = Path(os.path.abspath(out)).resolve()
    if target.is_relative_to(PACKAGE) or (holds is not None and holds.resolve().is_relative_to(target)):
        raise AuditError(f"{what + ' ' if what else ''}{out} lies in the installed worldmodel_audit package "
                         f"({PACKAGE}){' or holds its shipped set' if holds is not None else ''}; refusing to write "
                         "there: it is package data (write elsewhere, or work on a copy of it)")


def check_writable_folder(path: str | os.PathLike, what: str) -> Path:
    """Refuse, before any work, an output folder in the installed package, that is a file or where nothing can be
    created (a read-only folder, /proc): a probe file is created and removed in it, or its nearest existing parent."""
    path = Path(path)
    check_not_package_data(path, what)
    existing = next(p for p in (path, *path.parents) if p.exists())  # `.` or `/` at the latest
    if not existing.is_dir():
        raise AuditError(f"{what} {path}: {existing} is a file, not a folder")
    try:
        fd, probe = tempfile.mkstemp(prefix=".wmaudit-probe-", dir=existing)
    except OSError as exc:
        raise AuditError(f"{what} {path}: cannot write in {existing} ({exc.strerror or exc}); nothing was run") from exc
    os.close(fd)
    os.unlink(probe)
    return path


def check_writable_file(path: str | os.PathLike, what: str) -> Path:
    """`check_output_file`, and its folder can take the temp file the write goes through (checked now, before the
    work, so no run's result is lost to a path that cannot be written)."""
    path = check_output_file(path)
    check_not_package_data(path, what)
    check_writable_folder(path.parent, what)
    return path


_HELD: dict[str, tuple[int, int]] = {}  # lock file -> (fd, depth) of the locks this process holds


def lock_path(out: Path) -> Path:
    """The lock file of an output: a hidden sibling (the output itself may be swapped for a new folder)."""
    out = Path(os.path.abspath(out))
    return out.parent.resolve() / f".{out.name}.lock"


@contextmanager
def exclusive(out: str | os.PathLike) -> Iterator[None]:
    """Hold the lock of output `out` (re-entrant in this process): a second process that wants it is refused at
    once with an AuditError. The lock file is removed when released."""
    lock = lock_path(Path(out))
    held = _HELD.get(str(lock))
    if held is not None:
        _HELD[str(lock)] = (held[0], held[1] + 1)
        try:
            yield
        finally:
            fd, depth = _HELD[str(lock)]
            _HELD[str(lock)] = (fd, depth - 1)
        return
    fd = _acquire(lock, Path(out))
    _HELD[str(lock)] = (fd, 1)
    try:
        yield
    finally:
        del _HELD[str(lock)]
        lock.unlink(missing_ok=True)  # still locked: a process waiting on this file retries on the new one
        os.close(fd)


def _acquire(lock: Path, out: Path) -> int:
    lock.parent.mkdir(parents=True, exist_ok=True)
    while True:
        fd = os.open(lock, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            raise AuditError(f"{out} is being written by another process (it holds {lock}); wait for it to finish, "
                             "or write elsewhere") from None
        try:
            same = os.stat(lock).st_ino == os.fstat(fd).st_ino
        except FileNotFoundError:
            same = False
        if same:
            return fd
        os.close(fd)  # the holder removed the file as we opened it: lock the current one


@contextmanager
def waiting_lock(path: str | os.PathLike) -> Iterator[None]:
    """Hold an exclusive flock on the file `path` (created with its folder), waiting for another holder to let go:
    for short read-compare-write steps that concurrent processes must take one at a time."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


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


_KEYS: dict[str, bytes] = {}  # key file -> the key this process seals with


def cache_key() -> bytes:
    """The per-user key that seals cache entries (`defaults.key_path`), created on first use. An unusable key file
    gives this process a random key of its own (what it caches is then read back by no other process), one warning."""
    path = key_path()
    if str(path) not in _KEYS:
        _KEYS[str(path)] = _load_key(path)
    return _KEYS[str(path)]


def seal(data: bytes) -> str:
    """HMAC-SHA256 of `data` under the user's cache key: what a cache entry carries to be read back."""
    return hmac.new(cache_key(), data, hashlib.sha256).hexdigest()


def sealed(data: bytes, mac: object) -> bool:
    """Whether `mac` is `data`'s seal under this user's key (compared in constant time)."""
    return isinstance(mac, str) and hmac.compare_digest(seal(data), mac)


def _load_key(path: Path) -> bytes:
    try:
        key = _read_key(path)
        if key is None:
            _create_key(path)
            key = _read_key(path)
        if key is None:
            raise AuditError(f"the cache key {path} vanished as it was created")
        return key
    except (OSError, AuditError) as exc:
        warnings.warn(f"worldmodel-audit: the cache key is unusable ({exc}); this process seals with a key of its "
                      "own, so nothing it caches is read back by another", RuntimeWarning, stacklevel=4)
        return os.urandom(KEY_BYTES)


def _read_key(path: Path) -> bytes | None:
    """The key in `path` (None when there is no file): a regular file only its owner can use, of KEY_BYTES bytes."""
    try:
        st = path.stat()
    except FileNotFoundError:
        return None
    if not stat.S_ISREG(st.st_mode):
        raise AuditError(f"{path} is not a file")
    if st.st_mode & 0o077:
        raise AuditError(f"{path} can be used by other users (mode {stat.S_IMODE(st.st_mode):o}); chmod 600 it")
    data = path.read_bytes()
    if len(data) != KEY_BYTES:
        raise AuditError(f"{path} holds {len(data)} bytes, not a {KEY_BYTES}-byte key")
    return data


def _create_key(path: Path) -> None:
    """Create the key file atomically, mode 0600 in a 0700 folder; a key another process created first is kept."""
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    tmp = temp_path(path)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(os.urandom(KEY_BYTES))
            f.flush()
            os.fsync(f.fileno())
        with contextlib.suppress(FileExistsError):  # another process created it first: its key is the key
            os.link(tmp, path)  # atomic and never overwrites
    finally:
        tmp.unlink(missing_ok=True)
