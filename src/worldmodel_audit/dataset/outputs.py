"""Replacing a set folder: only a set of ours or an empty folder, never the shipped set, one writer at a time, files
that are not the set's kept, and a swap that a kill interrupted restored by the next run.

A set is written into a sibling temp folder and swapped in with two renames (`out` -> `.out.old-PID`, temp ->
`out`). A writer killed between them leaves no `out`: the next load or write of `out` renames the old set back. A
writer holds `out`'s lock (`fileio.exclusive`) from before it reads the set it extends until the swap, so a second
writer is refused instead of overwriting the first one's units.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from worldmodel_audit.core import fileio
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import exclusive, process_alive, remove_stale_temp_files
from worldmodel_audit.dataset.paths import MANIFEST, REFERENCE_SET

TEMP = ".tmp-"  # `.<name>.tmp-<pid>-<random>`: a set being written
OLD = ".old-"  # `.<name>.old-<pid>`: the set being replaced, between the swap's two renames


def is_audit_set(path: Path) -> bool:
    """`path` holds a set of ours: a manifest with our schema number, files and content hash."""
    try:
        manifest = json.loads((path / MANIFEST).read_text())
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(manifest, dict) and {"schema", "files", "content_hash"} <= set(manifest)


def check_not_package_data(out: Path) -> None:
    """Refuse a set output in the installed package (the shipped set's folder among them) or holding the shipped
    set, by any path."""
    fileio.check_not_package_data(out, holds=REFERENCE_SET)


def require_replaceable(out: Path) -> None:
    """An output may be created, or replace an empty folder or an audit set of ours; anything else is refused, and
    so is the shipped set's package folder."""
    out = Path(out)
    check_not_package_data(out)
    if not out.exists() and not out.is_symlink():
        return
    if out.is_symlink() or not out.is_dir():
        raise AuditError(f"{out} exists and is not an audit set; refusing to replace it (pick another output path)")
    if Path.cwd().resolve().is_relative_to(out.resolve()):
        raise AuditError(f"{out} is the working directory or holds it; refusing to replace it")
    if any(out.iterdir()) and not is_audit_set(out):
        raise AuditError(f"{out} is a folder that is not an audit set and not empty; refusing to replace it "
                         "(pick another output path, or empty it yourself)")


@contextmanager
def writing(out: str | os.PathLike) -> Iterator[None]:
    """Hold the write lock of set folder `out` (refused when another process holds it, never taken on the shipped
    set) and finish any swap a killed writer of it left half done."""
    out = Path(out)
    check_not_package_data(out)
    with exclusive(out):
        recover(out)
        yield


def _leftovers(out: Path, kind: str) -> list[Path]:
    """`out`'s temp or old folders (`kind`) of writers that no longer run, oldest first."""
    prefix = f".{out.name}{kind}"
    try:
        found = [p for p in out.parent.iterdir() if p.name.startswith(prefix)]
    except OSError:
        return []
    dead = [p for p in found if (pid := p.name[len(prefix):].split("-", 1)[0]).isdigit()
            and not process_alive(int(pid))]
    return sorted(dead, key=lambda p: p.stat().st_mtime_ns)


def recover(out: Path) -> None:
    """Restore the set a killed writer had renamed away (no `out`, an old folder of a dead writer), and remove the
    old folders and temp folders such writers left."""
    olds = _leftovers(out, OLD)
    if olds and not os.path.lexists(out):
        with contextlib.suppress(OSError):  # another process restored it first
            os.replace(olds.pop(), out)
    for leftover in [*olds, *_leftovers(out, TEMP)]:
        shutil.rmtree(leftover, ignore_errors=True)


def own_files(folder: Path) -> set[str]:
    """The names in a set folder that are the set's own: its manifest, each task's files and its image files."""
    try:
        manifest = json.loads((folder / MANIFEST).read_text())
        entries = [*manifest["files"].values(), *manifest.get("observations", {}).get("files", {}).values()]
        return {MANIFEST} | {str(e[k]) for e in entries for k in ("h5", "json") if k in e}
    except (OSError, ValueError, KeyError, TypeError, AttributeError, RecursionError):
        return {MANIFEST}


def keep_foreign(out: Path, new: Path) -> None:
    """Hard-link (else copy) every entry of the set folder `out` that is not the set's own (a user's notes, a model
    file) into the `new` set about to replace it, so the swap deletes none of them."""
    if not out.is_dir():
        return
    remove_stale_temp_files(out)  # killed writers' temp files inside the set are ours, not the user's
    own = own_files(out)
    for entry in sorted(out.iterdir()):
        if entry.name in own:
            continue
        target = new / entry.name
        if os.path.lexists(target):
            raise AuditError(f"{entry} is not part of the set, and the new set has a file of that name; move it out "
                             "of the folder first (nothing was replaced)")
        if entry.is_dir() and not entry.is_symlink():
            shutil.copytree(entry, target, symlinks=True, copy_function=_link)
        else:
            _link(entry, target)


def _link(source: str | os.PathLike, target: str | os.PathLike) -> None:
    try:
        os.link(source, target, follow_symlinks=False)
    except OSError:
        shutil.copy2(source, target, follow_symlinks=False)


def swap_into_place(tmp: Path, out: Path) -> None:
    """Replace `out` by `tmp` with renames, so a reader sees the old set or the new one, never a mix."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = out.with_name(f".{out.name}{OLD}{os.getpid()}")
    os.replace(out, old)
    os.replace(tmp, out)  # killed before this: `recover` renames `old` back
    shutil.rmtree(old, ignore_errors=True)


def temp_prefix(out: Path) -> str:
    return f".{out.name}{TEMP}"
