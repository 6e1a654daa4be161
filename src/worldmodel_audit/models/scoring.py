"""Batched scoring of audit-set branches and planner candidates, and the score cache."""

from __future__ import annotations

import fcntl
import os
from collections.abc import Collection, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.dataset.format import AuditSet, Branch
from worldmodel_audit.defaults import CACHE_DIR, CACHE_ENV
from worldmodel_audit.errors import AuditError
from worldmodel_audit.fileio import atomic_path
from worldmodel_audit.models.protocol import Batch, LoadedModel

DEFAULT_BATCH_SIZE = 256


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
    """The score cache's folder: $WMAUDIT_CACHE_DIR, else `defaults.CACHE_DIR` under the working directory."""
    return Path(os.environ.get(CACHE_ENV) or CACHE_DIR)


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
        with atomic_path(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, keys=keys, scores=scores)
    return scores


def _read_cache(path: Path, keys: np.ndarray) -> np.ndarray | None:
    try:
        with np.load(path, allow_pickle=False) as z:
            if np.array_equal(z["keys"], keys):
                return z["scores"]
    except (OSError, ValueError, KeyError):
        pass
    return None
