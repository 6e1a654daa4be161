"""The corpus on disk: counterexamples as JSON files, one folder per model, the smallest one per file.

A corpus holds one folder per model (`model_folder`: `<corpus>/<content hash>/`), so no model's counterexample
displaces another's; a corpus from before (its files at the top) is read as before, each file's recorded model
deciding whose it is. A folder holds one file per (unit, operator) (a planner's: per (unit, planner)), named
`<unit>-<operator>.json`, holding the
smallest counterexample found for it (`Counterexample.size`): a smaller one replaces it atomically (temp file and
rename, under a lock, so concurrent writers such as xdist workers never tear a file or let a larger one win), an
equal or larger one is not written. A counterexample carries everything needed to replay and re-score it without
the audit set it came from.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from worldmodel_audit.core.defaults import CORPUS_DIR
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import publish_new, waiting_lock, write_bytes
from worldmodel_audit.store.counterexample import Counterexample

LOCK = ".corpus.lock"  # beside the files: one save's read-compare-replace at a time


def save(cx: Counterexample, corpus: str | os.PathLike = CORPUS_DIR) -> tuple[Path, bool]:
    """Keep one counterexample per (unit, operator or planner), the smallest: returns (path, written), written
    False when the file there is as small or smaller (or the same counterexample). A replacement is atomic."""
    path = Path(corpus) / cx.filename
    data = (json.dumps(cx.to_json(), indent=1, allow_nan=False) + "\n").encode()
    if not path.exists() and publish_new(path, data):
        return path, True
    with waiting_lock(Path(corpus) / LOCK):
        kept = _kept(path)
        if kept is not None and (kept.identity == cx.identity or kept.size <= cx.size):
            return path, False
        write_bytes(path, data)
    return path, True


def _kept(path: Path) -> Counterexample | None:
    """The counterexample a corpus file holds now; None when there is none or it does not parse (it is replaced)."""
    try:
        return read(path)
    except AuditError:
        return None


def read(path: str | os.PathLike) -> Counterexample:
    """One counterexample file; a clear error names the file when it is unreadable or malformed."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise AuditError(f"{path}: no such counterexample file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AuditError(f"{path}: not valid JSON ({exc}); the file is corrupted or truncated") from exc
    except RecursionError:
        raise AuditError(f"{path}: its JSON is nested too deeply to be a counterexample") from None
    try:
        return Counterexample.from_json(doc, str(path))
    except TypeError as exc:
        raise AuditError(f"{path}: malformed counterexample ({exc})") from exc


def load(corpus: str | os.PathLike = CORPUS_DIR) -> list[Counterexample]:
    """Every counterexample of a corpus folder (none when it does not exist), sorted by file name."""
    root = Path(corpus)
    if not root.exists():
        return []
    if not root.is_dir():
        raise AuditError(f"{root}: a counterexample corpus must be a folder")
    # regular files only: a FIFO or device named *.json would block the read forever
    return [read(p) for p in sorted(root.glob("*.json")) if not p.name.startswith(".") and p.is_file()]


def model_folder(corpus: str | os.PathLike, model: Mapping[str, Any] | Any) -> Path:
    """The folder of one model's counterexamples in a corpus: `<corpus>/<its content hash, 16 characters>/` (a hash
    that is not plain hex is digested first; a model without one is filed under a digest of its spec)."""
    doc = model if isinstance(model, Mapping) else {"spec": model.spec, "content_hash": model.content_hash}
    digest = doc.get("content_hash")
    if digest is None:
        return Path(corpus) / f"unhashed-{hashlib.sha256(str(doc.get('spec')).encode()).hexdigest()[:16]}"
    text = str(digest).removeprefix("sha256:")
    plain = len(text) >= 16 and all(c in "0123456789abcdef" for c in text)
    return Path(corpus) / (text[:16] if plain else hashlib.sha256(text.encode()).hexdigest()[:16])


def save_for_model(cx: Counterexample, corpus: str | os.PathLike = CORPUS_DIR) -> tuple[Path, bool]:
    """Save a counterexample in its model's folder of the corpus (`model_folder`): no model's displaces another's."""
    return save(cx, model_folder(corpus, cx.model))


def load_all(corpus: str | os.PathLike = CORPUS_DIR) -> list[Counterexample]:
    """Every counterexample of a corpus: its own files (a flat corpus from before models had folders) and those
    of each model folder in it."""
    root = Path(corpus)
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) if root.is_dir() else []
    return [*load(root), *(cx for folder in folders for cx in load(folder))]


def is_of(cx: Counterexample, model: Any) -> bool:
    """The counterexample was found on this model: its recorded content hash (or, without one, spec) is the model's."""
    recorded = cx.model.get("content_hash")
    if model.content_hash is None or recorded is None:
        return model.content_hash is None and recorded is None and cx.model.get("spec") == model.spec
    return recorded == model.content_hash


def split_by_model(corpus: str | os.PathLike, model: Any) -> tuple[list[Counterexample], list[Counterexample]]:
    """(this model's counterexamples: its regression suite, every other model's: the opt-in transfer suite), each
    distinct; a file's recorded model decides, wherever in the corpus it lies."""
    cxs = load_all(corpus)
    return distinct(cx for cx in cxs if is_of(cx, model)), distinct(cx for cx in cxs if not is_of(cx, model))


PROVENANCE = ("found_at", "versions")  # when and with which libraries: not what a counterexample says


def gather(sources: Iterable[str | os.PathLike], into: str | os.PathLike) -> tuple[int, int]:
    """Save every counterexample of the `sources` corpora into `into`, each in its model's folder (the smallest of
    each unit and operator or planner): (found, written). Refused, writing nothing, when a file there of a name it
    writes is no counterexample, or when two records of one test id (the same finding of the same model) differ."""
    found = [(Path(source), cx) for source in sources for cx in load_all(source)]  # every model's folder
    targets = sorted({model_folder(into, cx.model) / cx.filename for _, cx in found})
    held = [(path, _held(path)) for path in targets]
    _check_agree([*((path.parent, cx) for path, cx in held if cx is not None), *found])
    return len(found), sum(save_for_model(cx, into)[1] for _, cx in found)  # each into its model's folder


def _held(path: Path) -> Counterexample | None:
    """The counterexample a file that `gather` may replace holds (None: no file); any other file is refused."""
    if not path.exists() and not path.is_symlink():
        return None
    if path.is_symlink() or not path.is_file():
        raise AuditError(f"{path} exists and is not a counterexample file; refusing to replace it (nothing was "
                         "written; gather into another folder, or move it away)")
    try:
        return read(path)
    except AuditError as exc:
        raise AuditError(f"{path} exists and is not a counterexample ({exc}); refusing to replace it (nothing was "
                         "written; gather into another folder, or move it away)") from None


def _check_agree(records: list[tuple[Path, Counterexample]]) -> None:
    """Two records of one test id must agree on everything but their provenance (`PROVENANCE`)."""
    first: dict[tuple[str, str], tuple[Path, dict[str, Any]]] = {}
    for where, cx in records:
        doc = {k: v for k, v in cx.to_json().items() if k not in PROVENANCE}
        seen = first.setdefault((model_folder("", cx.model).name, cx.filename, cx.key), (where, doc))
        differ = sorted(k for k in doc.keys() | seen[1].keys() if doc.get(k) != seen[1].get(k))
        if differ:
            raise AuditError(f"{seen[0]} and {where} hold counterexample {cx.test_id} with different "
                             f"{', '.join(differ)}; refusing to gather (nothing was written): keep the one you "
                             "trust and remove the other")


def distinct(cxs: Iterable[Counterexample]) -> list[Counterexample]:
    """One counterexample per (task, seed, operator, λ) (a planner's: per actions), whichever model found it first."""
    seen: dict[tuple, Counterexample] = {}
    for cx in cxs:
        seen.setdefault(cx.identity, cx)
    return list(seen.values())
