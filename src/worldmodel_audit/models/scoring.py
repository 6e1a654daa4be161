"""Batched scoring of audit-set branches and planner candidates, and the score cache."""

from __future__ import annotations

import hashlib
import warnings
import zipfile
from collections.abc import Collection, Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import REPEAT_CHECK_BATCHES, SOURCE_CONTROL_MODE, cache_dir
from worldmodel_audit.core.errors import AuditError, ModelError
from worldmodel_audit.core.fileio import atomic_path, seal, sealed, waiting_lock
from worldmodel_audit.core.keywords import renamed
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.core.usercode import ChildGone, TimedOut, guarded
from worldmodel_audit.dataset.format import AuditSet, Branch
from worldmodel_audit.dataset.observations import add_hint
from worldmodel_audit.models.isolated import Raised
from worldmodel_audit.models.protocol import Batch, LoadedModel

DEFAULT_BATCH_SIZE = 256


# ---- batching and scoring ----------------------------------------------------------------------


def _chunks(branches: list[Branch], batch_size: int) -> list[tuple[str, list[int]]]:
    """(env id, indices into `branches`) of each batch, in scoring order: at most `batch_size`, never two tasks."""
    by_task: dict[str, list[int]] = {}
    for i, b in enumerate(branches):
        by_task.setdefault(b.env_id, []).append(i)
    return [(env_id, idx[start:start + batch_size]) for env_id, idx in by_task.items()
            for start in range(0, len(idx), batch_size)]


def _batch_of(branches: list[Branch], env_id: str, chunk: list[int], observes: Sequence[str]) -> Batch:
    """The Batch of `branches[chunk]`, with the start images the model `observes`."""
    picked = [branches[i] for i in chunk]
    images = [b.start_images(observes) for b in picked] if observes else []
    return Batch(env_id=env_id, seeds=np.array([b.seed for b in picked], dtype=np.int64),
                 obs0=np.stack([b.obs[0] for b in picked]).astype(np.float32),
                 goal=np.stack([b.goal for b in picked]).astype(np.float32),
                 actions=np.stack([b.actions for b in picked]).astype(np.float32),
                 **{f"{kind}0": np.stack([im[kind] for im in images]) for kind in observes})


def batches(branches: list[Branch], batch_size: int = DEFAULT_BATCH_SIZE,
            observes: Sequence[str] = ()) -> Iterator[tuple[list[int], Batch]]:
    """(indices into `branches`, Batch) chunks that never mix tasks; with `observes`, each candidate's start images
    (`rgb0`, `depth0`) from the set."""
    for env_id, chunk in _chunks(branches, batch_size):
        yield chunk, _batch_of(branches, env_id, chunk, observes)


def as_scores(out: Any, n: int) -> tuple[np.ndarray, str | None]:
    """The model's output as float64 [n] ([n] or [n, 1] of real numbers), and what was wrong with it if anything:
    a malformed output becomes NaN (unsafe), never an exception. A score is a real number, so strings, complex
    numbers and objects are malformed even when they would convert."""
    try:
        arr = np.asarray(out.detach().cpu().numpy() if hasattr(out, "detach") else out)
    except Exception as exc:  # a broken __array__ is a malformed output, not a crash
        return np.full(n, np.nan), f"its output cannot be read as an array ({type(exc).__name__}: {exc})"
    if arr.dtype.kind not in "biuf":
        return np.full(n, np.nan), f"it returned {arr.dtype} values, not real numbers"
    if arr.shape not in ((n,), (n, 1)):
        return np.full(n,
                       np.nan), f"it returned shape {tuple(arr.shape)} for {n} candidates; expected [{n}] or [{n}, 1]"
    return arr.astype(np.float64).reshape(n), None


def check_tasks(model: LoadedModel, env_ids: Collection[str]) -> None:
    supported = model.tasks
    if supported is not None and not set(env_ids) <= set(supported):
        missing = sorted(set(env_ids) - set(supported))
        raise AuditError(f"model {model.spec} supports {', '.join(supported)}; cannot audit it on {', '.join(missing)}")


def check_control_mode(model: LoadedModel, aset: AuditSet) -> None:
    """A model that declares the control mode of its actions is scored only on a set whose actions are in it."""
    declared = model.control_mode
    other = {t: aset.control_mode_of(t) for t in aset.env_ids if declared and aset.control_mode_of(t) != declared}
    if other:
        held = ", ".join(f"{t} {mode}" for t, mode in other.items())
        where = ("the set it was converted from" if declared == SOURCE_CONTROL_MODE else
                 f"`wmaudit convert --control-mode {declared}` makes one")
        raise AuditError(f"model {model.spec} takes {declared} actions, but {aset.label} holds other actions ({held}); "
                         f"audit it on a set in {declared} ({where})")


def score_branches(model: LoadedModel, branches: list[Branch], batch_size: int = DEFAULT_BATCH_SIZE) -> np.ndarray:
    """Scores aligned with `branches` (NaN where the model's output was malformed)."""
    check_tasks(model, {b.env_id for b in branches})
    scores = np.full(len(branches), np.nan)
    with progress_bar(total=len(branches), desc=f"score {model.spec}", unit="candidate") as bar:
        for idx, batch in batches(branches, batch_size, model.observes):
            scores[idx] = score_batch(model, batch)
            bar.update(len(idx))
    return scores


def score_batch(model: LoadedModel, batch: Batch) -> np.ndarray:
    """One batch's scores as float64 [B] (NaN where malformed); a model exception, a call to os._exit, an end of its
    scoring process or a call past the model's time limit becomes a ModelError."""
    try:
        scores, problem = _scored(model, batch)
    except Exception as exc:  # user code that exits is a broken model, not a finished run
        raise _broken(model, exc, f"while scoring {len(batch)} {batch.env_id} candidates (seeds "
                                  f"{batch.seeds[:5].tolist()}...)") from None
    if problem:
        _warn_once(f"model {model.spec}: {problem}; these scores count as unsafe")
    return scores


def _scored(model: LoadedModel, batch: Batch) -> tuple[np.ndarray, str | None]:
    """(scores, what was malformed): in the model's scoring child, whose time limit its parent keeps, or here."""
    if getattr(model.model, "isolated", False) is True:
        return model.model.scores(batch, model.timeout)
    try:
        with guarded(model.timeout):
            return as_scores(model.model.score(batch), len(batch))
    except SystemExit as exc:
        raise Raised(type(exc).__name__, str(exc)) from exc


def _broken(model: LoadedModel, exc: Exception, where: str) -> ModelError:
    """The one line for a model that raised, exited, ended its process or ran past its time limit."""
    if isinstance(exc, TimedOut):
        return ModelError(f"model {model.spec} did not return within {model.timeout:g} s (--timeout) {where}")
    if isinstance(exc, ChildGone):
        return ModelError(f"model {model.spec} ended its scoring process ({exc}) {where}; a model may not end, "
                          "exec or replace its process")
    if isinstance(exc, ModelError):
        return exc
    kind = exc.kind if isinstance(exc, Raised) else type(exc).__name__
    return ModelError(f"model {model.spec} raised {kind}: {exc} {where}")


def score_kind_hint(model: LoadedModel, scores: np.ndarray) -> str | None:
    """One line when a probability model's finite scores do not look like probabilities (some outside [0, 1], or
    all negative): a planner objective that should declare `score_kind: objective`. None otherwise."""
    finite = np.asarray(scores, np.float64)
    finite = finite[np.isfinite(finite)]
    if not model.probabilities or not finite.size or (finite.min() >= 0 and finite.max() <= 1):
        return None
    return (f"hint: {model.spec} scores lie in [{finite.min():.3g}, {finite.max():.3g}], not [0, 1]; if they are a "
            "planner objective (a predicted return, a negative distance), declare it: --world-model-score-kind "
            "objective (or a `score_kind = \"objective\"` attribute, or score_kind in the file's "
            "worldmodel_audit.json)")


Images = Mapping[str, np.ndarray]  # one start's camera images by kind (`rgb`, `depth`): [cams, H, W, C]


def candidate_batch(env_id: str, seed: int, obs0: np.ndarray, goal: np.ndarray, actions: np.ndarray,
                    images: Images | None = None) -> Batch:
    """K candidate action sequences [K, H, A] from one start (s0, g), as one Batch of fresh arrays (what the model
    writes into them reaches nothing of the caller's); every candidate shares the start's camera `images` (`rgb0`,
    `depth0`) when given."""
    k = len(actions)
    return Batch(env_id=env_id, seeds=np.full(k, seed, np.int64),
                 obs0=np.repeat(np.asarray(obs0, np.float32)[None], k, 0),
                 goal=np.repeat(np.asarray(goal, np.float32)[None], k, 0),
                 actions=np.array(actions, np.float32),  # a copy: a model that writes into it changes nothing else
                 **{f"{kind}0": np.repeat(np.asarray(a)[None], k, 0) for kind, a in (images or {}).items()})


def check_images(model: LoadedModel, aset: AuditSet) -> None:
    """An image model needs a set that carries its camera observations; say how to add them."""
    if model.observes and aset.observations is None:
        mode = "rgbd" if "depth" in model.observes else "rgb"
        raise AuditError(f"model {model.spec} observes {', '.join(model.observes)}, and {aset.label} carries no "
                         f"camera observations; add them: {add_hint(aset.label, mode)}")


def start_images(model: LoadedModel, branch: Branch) -> Images | None:
    """The camera images at a branch's start that `model` observes (None for a state-only model)."""
    return branch.start_images(model.observes) if model.observes else None


def images_at(model: LoadedModel, aset: AuditSet, env_id: str, seed: int) -> Images | None:
    """The camera images at the start (task, seed) of `aset` that `model` observes (None for a state-only model)."""
    if not model.observes:
        return None
    check_images(model, aset)
    return aset.observations.read(env_id, seed, model.observes)  # type: ignore[union-attr]


def _require_images(model: LoadedModel, images: Images | None) -> None:
    lacking = [k for k in model.observes if images is None or k not in images]
    if lacking:
        raise AuditError(f"model {model.spec} observes {', '.join(lacking)}, and this start comes with no such "
                         "camera images (they come from an audit set that carries them: wmaudit add-observations)")


def score_candidates(model: LoadedModel, env_id: str, seed: int, obs0: np.ndarray, goal: np.ndarray,
                     actions: np.ndarray, images: Images | None = None) -> np.ndarray:
    """Scores of K candidate action sequences [K, H, A] from one start (s0, g), as a planner compares them; an
    image model also needs the start's camera `images` (`start_images`)."""
    check_tasks(model, {env_id})
    _require_images(model, images)
    return score_batch(model, candidate_batch(env_id, seed, obs0, goal, actions, _observed(model, images)))


def _observed(model: LoadedModel, images: Images | None) -> Images | None:
    """Only the kinds the model observes: a state-only model's batch never carries images."""
    return {k: images[k] for k in model.observes} if images and model.observes else None


def is_differentiable(model: LoadedModel) -> bool:
    """The model gives action gradients (`score_and_grad`), so gradient planners can attack it."""
    return bool(getattr(model.model, "differentiable", False)) and callable(getattr(model.model, "score_and_grad",
                                                                                    None))


def gradient_candidates(model: LoadedModel, env_id: str, seed: int, obs0: np.ndarray, goal: np.ndarray,
                        actions: np.ndarray, images: Images | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Scores [K] (NaN where malformed) and action gradients [K, H, A] (zero where not finite) of K candidates."""
    if not is_differentiable(model):
        raise AuditError(f"model {model.spec} gives no action gradients (no score_and_grad): use a sampling "
                         "planner (cem, mppi, shooting)")
    check_tasks(model, {env_id})
    _require_images(model, images)
    batch = candidate_batch(env_id, seed, obs0, goal, actions, _observed(model, images))
    try:
        scores, problem, grad = _scored_with_grads(model, batch)
    except AuditError:  # what a model's score_and_grad says it cannot do
        raise
    except Exception as exc:
        raise _broken(model, exc, "in score_and_grad") from None
    if grad.shape != batch.actions.shape:
        raise AuditError(f"model {model.spec}: score_and_grad returned gradients of shape {grad.shape}, expected "
                         f"{batch.actions.shape}")
    if problem:
        _warn_once(f"model {model.spec}: {problem}; these scores count as unsafe")
    return scores, np.where(np.isfinite(grad), grad, 0.0)


def _scored_with_grads(model: LoadedModel, batch: Batch) -> tuple[np.ndarray, str | None, np.ndarray]:
    """(scores, what was malformed, action gradients float64) from the model's scoring child, or from here."""
    if getattr(model.model, "isolated", False) is True:
        return model.model.scores_and_grads(batch, model.timeout)
    try:
        with guarded(model.timeout):
            out, grad = model.model.score_and_grad(batch)
            scores, problem = as_scores(out, len(batch))
            return scores, problem, np.asarray(grad, np.float64)
    except SystemExit as exc:
        raise Raised(type(exc).__name__, str(exc)) from exc


# ---- score cache --------------------------------------------------------------------------------


def default_cache_dir() -> Path:
    """The score cache's folder: $WMAUDIT_CACHE_DIR, else `defaults.CACHE_DIR` under the working directory."""
    return cache_dir()


def _branch_keys(aset: AuditSet) -> np.ndarray:
    return np.array([f"{b.env_id}/{b.episode_id}" for b in aset.branches])


@renamed(aset="audit_set")
def score_audit_set(model: LoadedModel, audit_set: AuditSet, cache_dir: Path | None = None,
                    batch_size: int = DEFAULT_BATCH_SIZE) -> np.ndarray:
    """Scores for every branch of the set, cached by (model content hash, audit set content hash), both whole.

    Concurrent processes (xdist workers) serialise on a lock file, so the set is scored once. Before scores are
    cached, batches drawn across the run are scored again (`repeat_sample`): a model whose scores differ between
    the two calls is never cached. A cache file carries an HMAC over its key and contents under the user's key
    (`fileio.seal`); one that does not match (damaged, edited, or sealed under another key) is scored again.
    """
    aset = audit_set
    check_control_mode(model, aset)
    check_images(model, aset)
    if cache_dir is None or uncached_reason(model, aset) is not None:
        return score_branches(model, aset.branches, batch_size)
    key = f"{model.content_hash}\n{set_cache_key(model, aset)}"
    path = cache_dir / f"{_file_key(str(model.content_hash))}-{_file_key(set_cache_key(model, aset))}.npz"
    keys = _branch_keys(aset)
    try:
        with waiting_lock(path.with_suffix(".lock")):
            cached = _read_cache(path, key, keys)
            if cached is not None:
                return cached
            scores = score_branches(model, aset.branches, batch_size)
            if not _repeatable(model, aset, scores, batch_size, key):
                return scores
            with atomic_path(path) as tmp, open(tmp, "wb") as f:
                np.savez(f, keys=keys, scores=scores, key=np.array(key),
                         hmac=np.array(seal(_content(key, keys, scores))))
    except OSError as exc:  # a read-only or unusable cache folder: score without it
        _warn_once(f"worldmodel-audit: the score cache {cache_dir} is unusable ({exc}); scoring without a cache")
        return score_branches(model, aset.branches, batch_size)
    return scores


def set_cache_key(model: LoadedModel, aset: AuditSet) -> str:
    """What of the set keys a model's cached scores: its content hash, the tasks of a partial view, and for an
    image model the start images' hashes (they lie outside the content hash)."""
    key = aset.content_hash if not aset.left_out else f"{aset.content_hash}:{','.join(aset.env_ids)}"
    if model.observes and aset.observations is not None:
        key += f":obs:{aset.observations.digest}"
    return key


def uncached_reason(model: LoadedModel, aset: AuditSet) -> str | None:
    """Why these scores may not be cached (None when they may): the cache key must come from verified data."""
    if model.content_hash is None:
        return (f"{model.spec} has no content_hash, so its scores could change without notice; give the model a "
                "`content_hash` attribute that changes with its weights and code to enable the cache")
    if not aset.verified:
        return f"{aset.label} was loaded without verifying its data hashes"
    if (model.spec, model.content_hash) in _UNREPEATABLE:
        return f"{model.spec} gave different scores for the same batch on two calls"
    return None


_UNREPEATABLE: set[tuple[str, str | None]] = set()  # models seen to score one batch differently on two calls


def repeatable(model: LoadedModel, first: np.ndarray, again: np.ndarray) -> bool:
    """Whether two scorings of one batch agree (NaN agreeing with NaN); a model whose do not is never cached again
    in this process, with one warning."""
    if np.array_equal(first, again, equal_nan=True):
        return True
    _UNREPEATABLE.add((model.spec, model.content_hash))
    _warn_once(f"model {model.spec} gave different scores for the same batch on two calls (at most "
               f"{float(np.nanmax(np.abs(np.asarray(first) - np.asarray(again)), initial=0)):.3g} apart); its scores "
               "are not cached: make score() deterministic, or drop its content_hash")
    return False


def repeat_sample(n_batches: int, seed_text: str, k: int = REPEAT_CHECK_BATCHES) -> list[int]:
    """Which of `n_batches` batches to score again: one from each of `k` equal stretches of the run, drawn with a
    seed from `seed_text` (every batch when there are at most `k`)."""
    if n_batches <= 0:
        return []
    rng = np.random.default_rng(int(hashlib.sha256(seed_text.encode()).hexdigest()[:16], 16))
    return [int(rng.choice(part)) for part in np.array_split(np.arange(n_batches), min(k, n_batches))]


def _repeatable(model: LoadedModel, aset: AuditSet, scores: np.ndarray, batch_size: int, key: str) -> bool:
    """Score batches drawn across the set again (`repeat_sample`) and compare each (`repeatable`)."""
    chunks = _chunks(aset.branches, batch_size)
    for i in repeat_sample(len(chunks), key):
        env_id, chunk = chunks[i]
        if not repeatable(model, scores[chunk], score_batch(model, _batch_of(aset.branches, env_id, chunk,
                                                                              model.observes))):
            return False
    return True


def _file_key(text: str) -> str:
    """A cache file name part from any string: the sha256 of all of it (a model's own content_hash may hold
    anything, `../` included, and two hashes may share any prefix)."""
    return hashlib.sha256(text.encode()).hexdigest()


def _content(key: str, keys: np.ndarray, scores: np.ndarray) -> bytes:
    """What a cache file's seal (the user's HMAC, `fileio.seal`) covers: sha256 of its key, branch keys and scores."""
    h = hashlib.sha256(key.encode())
    h.update("\n".join(map(str, keys)).encode())
    h.update(np.ascontiguousarray(scores, np.float64).tobytes())
    return h.digest()


_WARNED: set[str] = set()


def _warn_once(message: str) -> None:
    if message not in _WARNED:
        _WARNED.add(message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)


def _read_cache(path: Path, key: str, keys: np.ndarray) -> np.ndarray | None:
    """The cached scores, when the file is whole: its key, branch keys and seal all match."""
    try:
        with np.load(path, allow_pickle=False) as z:
            scores = z["scores"]
            if str(z["key"]) == key and np.array_equal(z["keys"], keys) and scores.shape == keys.shape \
                    and sealed(_content(key, keys, scores), str(z["hmac"])):
                return scores
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile):
        pass  # missing or damaged: scored again and rewritten
    return None
