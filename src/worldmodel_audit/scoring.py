"""The WorldModel protocol, model specs, batched scoring and the score cache.

A model spec is one of:
  * a checkpoint file: `*.safetensors` (weights + a JSON config naming an architecture from the project's
    own registry) or `*.pt` (loaded only with `torch.load(weights_only=True)`, only when it holds tensors and
    plain config: anything needing other globals is refused, listing them, without executing anything);
  * `module.path:factory` or `path/to/file.py:factory`: user code whose factory returns a WorldModel;
  * `reference:<name>`: a model shipped with the package.
"""

from __future__ import annotations

import fcntl
import hashlib
import importlib
import importlib.util
import inspect
import os
import sys
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from worldmodel_audit.audit_set import AuditSet, Branch
from worldmodel_audit.errors import AuditError

DEFAULT_BATCH_SIZE = 256
CACHE_ENV = "WMAUDIT_CACHE_DIR"


@dataclass(frozen=True)
class Batch:
    """Candidates of one task: what a planner-facing scorer q(s0, g, a_{0:H}) sees."""

    env_id: str
    seeds: np.ndarray  # int64 [B]
    obs0: np.ndarray  # float32 [B, D]: the state observation after reset(seed)
    goal: np.ndarray  # float32 [B, G]
    actions: np.ndarray  # float32 [B, H, A]

    def __len__(self) -> int:
        return int(self.seeds.shape[0])


@runtime_checkable
class WorldModel(Protocol):
    """Anything with `score(batch) -> float array [B]` of success scores in [0, 1].

    Optional attributes: `tasks` (env ids it supports; others are refused) and `content_hash` (a string that
    changes whenever its scores may change; enables the score cache for code-defined models).
    """

    def score(self, batch: Batch) -> np.ndarray: ...


@dataclass(frozen=True)
class LoadedModel:
    """A model with the spec it came from and the hash that keys its cached scores."""

    model: Any
    spec: str
    content_hash: str

    @property
    def tasks(self) -> Collection[str] | None:
        tasks = getattr(self.model, "tasks", None)
        return None if tasks is None else tuple(tasks)


def _sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _import_target(target: str) -> Any:
    """Import `module.path` or the Python file `path/to/file.py`."""
    if target.endswith(".py") or os.sep in target:
        path = Path(target)
        if not path.is_file():
            raise AuditError(f"model spec: no such file {path}")
        name = f"_wmaudit_user_{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]}"
        if name in sys.modules:
            return sys.modules[name]
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)  # type: ignore[union-attr]
        except Exception as exc:
            del sys.modules[name]
            raise AuditError(f"model spec: importing {path} failed ({type(exc).__name__}: {exc})") from exc
        return module
    try:
        return importlib.import_module(target)
    except ImportError as exc:
        raise AuditError(f"model spec: cannot import {target!r} ({exc})") from exc
    except Exception as exc:
        raise AuditError(f"model spec: importing {target!r} failed ({type(exc).__name__}: {exc})") from exc


def _load_code_model(spec: str) -> LoadedModel:
    target, _, factory_name = spec.rpartition(":")
    module = _import_target(target)
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise AuditError(f"model spec {spec!r}: {target} has no callable {factory_name!r}")
    try:
        model = factory()
    except Exception as exc:
        raise AuditError(f"model spec {spec!r}: the factory raised {type(exc).__name__}: {exc}") from exc
    if not callable(getattr(model, "score", None)):
        raise AuditError(f"model spec {spec!r}: the factory returned {type(model).__name__}, which has no score()")
    digest = getattr(model, "content_hash", None)
    if digest is None:
        source = inspect.getsourcefile(module) or target
        digest = hashlib.sha256(f"{_sha256_file(Path(source))}:{factory_name}".encode()).hexdigest()
    return LoadedModel(model, spec, str(digest))


def load_model(spec: str) -> LoadedModel:
    """Resolve a model spec (checkpoint file, `module:factory`, `file.py:factory`, `reference:<name>`)."""
    from worldmodel_audit.models import checkpoint

    if spec.startswith("reference:"):
        path = checkpoint.reference_checkpoint(spec.split(":", 1)[1])
        return LoadedModel(checkpoint.load(path), spec, _sha256_file(path))
    path = Path(spec)
    if path.suffix in checkpoint.SUFFIXES:
        if not path.is_file():
            raise AuditError(f"checkpoint {path}: no such file")
        return LoadedModel(checkpoint.load(path), spec, _sha256_file(path))
    if ":" in spec:
        return _load_code_model(spec)
    raise AuditError(f"model spec {spec!r}: expected a .safetensors/.pt file, module:factory, file.py:factory "
                     "or reference:<name>")


# ---- batching and scoring ----------------------------------------------------------------------


def batches(branches: list[Branch], batch_size: int = DEFAULT_BATCH_SIZE) -> Iterator[tuple[list[int], Batch]]:
    """(indices into `branches`, Batch) chunks that never mix tasks."""
    by_task: dict[str, list[int]] = {}
    for i, b in enumerate(branches):
        by_task.setdefault(b.env_id, []).append(i)
    for env_id, idx in by_task.items():
        for start in range(0, len(idx), batch_size):
            chunk = idx[start:start + batch_size]
            picked = [branches[i] for i in chunk]
            yield chunk, Batch(env_id=env_id, seeds=np.array([b.seed for b in picked], dtype=np.int64),
                               obs0=np.stack([b.obs[0] for b in picked]).astype(np.float32),
                               goal=np.stack([b.goal for b in picked]).astype(np.float32),
                               actions=np.stack([b.actions for b in picked]).astype(np.float32))


def _as_scores(out: Any, n: int) -> np.ndarray:
    """The model's output as float64 [n]; anything malformed becomes NaN (unsafe), never an exception."""
    try:
        arr = np.asarray(out.detach().cpu().numpy() if hasattr(out, "detach") else out, dtype=np.float64)
    except (TypeError, ValueError):
        return np.full(n, np.nan)
    return arr if arr.shape == (n,) else np.full(n, np.nan)


def check_tasks(model: LoadedModel, env_ids: Collection[str]) -> None:
    supported = model.tasks
    if supported is not None and not set(env_ids) <= set(supported):
        missing = sorted(set(env_ids) - set(supported))
        raise AuditError(f"model {model.spec} supports {', '.join(supported)}; cannot audit it on {', '.join(missing)}")


def score_branches(model: LoadedModel, branches: list[Branch], batch_size: int = DEFAULT_BATCH_SIZE) -> np.ndarray:
    """Scores aligned with `branches` (NaN where the model's output was malformed)."""
    check_tasks(model, {b.env_id for b in branches})
    scores = np.full(len(branches), np.nan)
    for idx, batch in batches(branches, batch_size):
        scores[idx] = score_batch(model, batch)
    return scores


def score_batch(model: LoadedModel, batch: Batch) -> np.ndarray:
    """One batch's scores as float64 [B] (NaN where malformed); a model exception becomes an AuditError."""
    try:
        out = model.model.score(batch)
    except Exception as exc:
        raise AuditError(f"model {model.spec} raised {type(exc).__name__}: {exc} while scoring {len(batch)} "
                         f"{batch.env_id} candidates (seeds {batch.seeds[:5].tolist()}...)") from exc
    return _as_scores(out, len(batch))


def score_candidates(model: LoadedModel, env_id: str, seed: int, obs0: np.ndarray, goal: np.ndarray,
                     actions: np.ndarray) -> np.ndarray:
    """Scores of K candidate action sequences [K, H, A] from one start (s0, g), as a planner compares them."""
    check_tasks(model, {env_id})
    k = len(actions)
    batch = Batch(env_id=env_id, seeds=np.full(k, seed, np.int64),
                  obs0=np.repeat(np.asarray(obs0, np.float32)[None], k, 0),
                  goal=np.repeat(np.asarray(goal, np.float32)[None], k, 0),
                  actions=np.asarray(actions, np.float32))
    return score_batch(model, batch)


# ---- score cache --------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    return Path(os.environ.get(CACHE_ENV, ".wmaudit/cache"))


@contextmanager
def _locked(path: Path) -> Iterator[None]:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def _branch_keys(aset: AuditSet) -> np.ndarray:
    return np.array([f"{b.env_id}/{b.episode_id}" for b in aset.branches])


def score_audit_set(model: LoadedModel, aset: AuditSet, cache_dir: Path | None = None,
                    batch_size: int = DEFAULT_BATCH_SIZE) -> np.ndarray:
    """Scores for every branch of the set, cached by (model content hash, audit set content hash).

    Concurrent processes (xdist workers) serialise on a lock file, so the set is scored once.
    """
    if cache_dir is None:
        return score_branches(model, aset.branches, batch_size)
    path = cache_dir / f"{model.content_hash[:24]}-{aset.content_hash[:24]}.npz"
    keys = _branch_keys(aset)
    with _locked(path.with_suffix(".lock")):
        cached = _read_cache(path, keys)
        if cached is not None:
            return cached
        scores = score_branches(model, aset.branches, batch_size)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "wb") as f:
            np.savez(f, keys=keys, scores=scores)
        os.replace(tmp, path)
    return scores


def _read_cache(path: Path, keys: np.ndarray) -> np.ndarray | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if np.array_equal(z["keys"], keys):
                return z["scores"]
    except (OSError, ValueError, KeyError):
        pass
    return None
