"""Render each base's start images into a set (`wmaudit build --obs`, `wmaudit add-observations`).

Each start is rendered by its own reset(seed) on a rebuilt scene in an env made with obs_mode `rgb` or `rgbd`, and
kept only when that env's start has the set's state hash and goal. Every start is rendered, also where the set
already holds images: a stored image is kept only where it agrees with the fresh render (`images_agree`), so an
image edited together with its manifest hash is caught and replaced. Each task's image file is written atomically,
then the manifest; when every stored image agrees, a second run writes nothing.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import OBS_KINDS, OBS_MODES
from worldmodel_audit.core.errors import AuditError, AuditSetError
from worldmodel_audit.core.fileio import remove_stale_temp_files, write_json
from worldmodel_audit.core.keywords import renamed
from worldmodel_audit.core.progress import progress_bar
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import observations as obs
from worldmodel_audit.dataset import outputs
from worldmodel_audit.sim.executor import make_executor
from worldmodel_audit.sim.pool import simulator_for
from worldmodel_audit.sim.replay import Starts

SEEDS_PER_JOB = 10


@dataclass(frozen=True)
class RenderJob:
    """Starts of one task to render in a worker: plain values an executor ships."""

    env_id: str
    seeds: tuple[int, ...]
    source: Starts  # the set's physics and the recorded starts of `seeds`
    obs_mode: str


@dataclass(frozen=True)
class Added:
    """What `add_observations` did: starts rendered and kept, the image files' bytes, and the seconds taken."""

    path: Path
    label: str
    obs_mode: str
    rendered: int
    kept: int
    nbytes: int
    seconds: float


def render_job(job: RenderJob) -> list[dict[str, Any]]:
    """Render the start images of `job.seeds` in this process's image env of the task."""
    sim = simulator_for(job.env_id, job.source.sim_backend, obs_mode=job.obs_mode)
    out = []
    for seed in job.seeds:
        start = sim.start_images(seed, job.source.recorded_start(job.env_id, seed))
        images = {"rgb": start.rgb} if start.depth is None else {"rgb": start.rgb, "depth": start.depth}
        out.append({"env_id": job.env_id, "seed": int(seed), "cameras": list(start.cameras), "images": images,
                    "init_state_sha256": start.init_state_sha256, "goal": np.asarray(start.goal, np.float32)})
    return out


def starts(aset: fmt.AuditSet) -> dict[str, dict[int, tuple[str, np.ndarray]]]:
    """Every base's start per task: seed -> (state hash, goal), from the set's positives."""
    out: dict[str, dict[int, tuple[str, np.ndarray]]] = {env_id: {} for env_id in aset.env_ids}
    for unit in aset.units.values():
        out[unit.env_id][unit.seed] = (unit.positive.init_state_sha256, unit.positive.goal)
    return {env_id: dict(sorted(seeds.items())) for env_id, seeds in out.items()}


@renamed(path="audit_set")
def add_observations(audit_set: str | os.PathLike | None, obs_mode: str = "rgb", workers: int = 1,
                     executor: str = "local", address: str | None = None, progress: bool | None = None) -> Added:
    """Add the start images of every base of the set folder `audit_set`: every start rendered, stored images kept
    where they agree with the render, the others (missing, damaged or edited) written anew."""
    if obs_mode not in OBS_MODES:
        raise AuditError(f"--obs {obs_mode!r}: choose from {', '.join(OBS_MODES)}")
    begin = time.perf_counter()
    root = fmt.resolve_set_path(audit_set)
    with outputs.writing(root):  # never the shipped set; one writer of the set at a time
        remove_stale_temp_files(root)  # what a killed run of this left in the set
        aset = fmt.load(root)
        mode = _mode_after(aset.observations, obs_mode)
        wanted = starts(aset)
        fresh = render_starts(aset, wanted, mode, workers, executor, address, progress)
        stored = {env_id: _intact(aset.observations, env_id, seeds, mode) for env_id, seeds in wanted.items()}
        kept = {env_id: {s: m for s, m in stored[env_id].items() if _agree(m, fresh[env_id][s])} for env_id in wanted}
        rendered = {env_id: {s: m for s, m in fresh[env_id].items() if s not in kept[env_id]} for env_id in wanted}
        n_rendered, n_kept = sum(len(r) for r in rendered.values()), sum(len(k) for k in kept.values())
        if n_rendered or aset.observations is None or aset.observations.mode != mode:
            try:
                _write(aset, mode, kept, rendered)
            except OSError as exc:
                raise AuditError(f"cannot write the images into {aset.label} ({exc}); nothing of the set "
                                 "changed") from exc
    return Added(aset.path, aset.label, mode, n_rendered, n_kept, _nbytes(aset.path), time.perf_counter() - begin)


def render_starts(aset: fmt.AuditSet, wanted: Mapping[str, Mapping[int, tuple[str, np.ndarray]]], mode: str,
                  workers: int = 1, executor: str = "local", address: str | None = None,
                  progress: bool | None = None) -> dict[str, dict[int, dict]]:
    """Render the images of every start in `wanted` from the set's recorded starts (each must be the set's)."""
    jobs = [RenderJob(env_id, chunk, aset.starts([(env_id, s) for s in chunk]), mode)
            for env_id, seeds in wanted.items() for chunk in _chunks(list(seeds))]
    rendered = _render(jobs, wanted, workers, executor, address, progress)
    return {env_id: rendered.get(env_id, {}) for env_id in wanted}


def _agree(stored: Mapping[str, Any], fresh: Mapping[str, Any]) -> bool:
    """Stored images of a start agree with a fresh render of it, in every kind and camera."""
    return list(stored["cameras"]) == list(fresh["cameras"]) and all(
        kind in fresh["images"] and obs.images_agree(image, fresh["images"][kind])
        for kind, image in stored["images"].items())


def image_problems(aset: fmt.AuditSet, workers: int = 1, executor: str = "local", address: str | None = None,
                   progress: bool | None = None) -> list[dict[str, Any]]:
    """The starts whose stored images do not agree with a fresh render (or do not read back): what `verify` adds
    for a set with images. An image edited with its manifest hash restated is caught here, not by its hash."""
    if aset.observations is None:
        return []
    wanted = starts(aset)
    fresh = render_starts(aset, wanted, aset.observations.mode, workers, executor, address, progress)
    stored = {env_id: _intact(aset.observations, env_id, seeds, aset.observations.mode)
              for env_id, seeds in wanted.items()}
    return [{"env_id": env_id, "unit_id": f"{env_id} seed {seed}", "check": "images",
             "detail": "images: " + ("the stored images differ from a fresh render of the start (edited?)"
                                     if seed in stored[env_id] else "missing or damaged")}
            for env_id, seeds in wanted.items() for seed in seeds
            if seed not in stored[env_id] or not _agree(stored[env_id][seed], fresh[env_id][seed])]


def _chunks(seeds: list[int]) -> list[tuple[int, ...]]:
    return [tuple(seeds[i:i + SEEDS_PER_JOB]) for i in range(0, len(seeds), SEEDS_PER_JOB)]


def _mode_after(current: obs.Observations | None, asked: str) -> str:
    """The set's obs mode after adding `asked`: rgbd stays rgbd (it holds rgb too)."""
    if current is not None and set(OBS_KINDS[asked]) <= set(current.kinds):
        return current.mode
    return asked


def _intact(current: obs.Observations | None, env_id: str, seeds: Mapping[int, Any], mode: str) -> dict[int, dict]:
    """The images of `seeds` already in the set that read back intact in every kind of `mode` (else none)."""
    if current is None or env_id not in current.entry["files"]:
        return {}
    kept = {}
    for seed in seeds:
        try:
            kept[seed] = {"cameras": current.cameras(env_id), "images": current.read(env_id, seed, OBS_KINDS[mode])}
        except AuditSetError:
            continue  # missing, of another mode, or damaged: rendered again
    return kept


def _render(jobs: list[RenderJob], wanted: Mapping[str, Mapping[int, tuple[str, np.ndarray]]], workers: int,
            executor: str, address: str | None, progress: bool | None) -> dict[str, dict[int, dict]]:
    """Render every job; each start must be the set's start (state hash and goal), or nothing is written."""
    out: dict[str, dict[int, dict]] = {}
    if not jobs:
        return out  # nothing to render: no simulator, no worker processes
    total = sum(len(j.seeds) for j in jobs)
    with make_executor(executor, workers, address) as ex, \
            progress_bar(total=total, desc="render starts", unit="start", enabled=progress) as bar:
        for results in ex.map(render_job, jobs):
            for r in results:
                digest, goal = wanted[r["env_id"]][r["seed"]]
                if r["init_state_sha256"] != digest or not np.array_equal(r["goal"], goal):
                    raise AuditError(f"{r['env_id']} seed {r['seed']}: the image env's start differs from the set's "
                                     "(state hash or goal); no images were written")
                out.setdefault(r["env_id"], {})[r["seed"]] = r
            bar.update(len(results))
    return out


def _write(aset: fmt.AuditSet, mode: str, kept: Mapping[str, Mapping[int, dict]],
           rendered: Mapping[str, Mapping[int, dict]]) -> None:
    """Write each task's image file atomically, then the manifest (old and new images of a start are equal)."""
    files = {}
    for env_id in aset.env_ids:
        merged = {**kept.get(env_id, {}), **rendered.get(env_id, {})}
        if not merged:
            continue
        cameras = next(iter(merged.values()))["cameras"]
        shape = next(iter(merged.values()))["images"]["rgb"].shape[1:3]
        hashes = obs.write_task_file(aset.path / obs.file_name(env_id), {s: m["images"] for s, m in merged.items()})
        files[env_id] = obs.task_entry(env_id, cameras, shape, hashes)
    manifest = {**aset.manifest, obs.MANIFEST_KEY: {"obs_mode": mode, "files": files}}
    write_json(aset.path / fmt.MANIFEST, manifest)


def _nbytes(root: Path) -> int:
    """Bytes of the set's image files."""
    return sum(p.stat().st_size for p in root.glob("*.obs.h5"))
