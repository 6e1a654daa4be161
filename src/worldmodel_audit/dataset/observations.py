"""Camera observations of each base's start state: per task a file `<EnvId>.obs.h5` beside its trajectories.

One group per base seed (`seed_<s>`): `rgb` uint8 [cams, H, W, 3] and, with obs_mode `rgbd`, `depth` int16
[cams, H, W, 1] in millimetres, gzip-compressed. The manifest's optional `observations` entry names each file, its
cameras and resolution, and every image's sha256. The entry is outside the content hash, so a set without images
loads and hashes as before. Images are read only when asked for, and each is checked against its hash then.
"""

from __future__ import annotations

import functools
import hashlib
import json
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from worldmodel_audit.core.defaults import IMAGE_FRACTION, IMAGE_LEVELS, OBS_KINDS
from worldmodel_audit.core.errors import AuditSetError
from worldmodel_audit.core.fileio import atomic_path
from worldmodel_audit.dataset import hdf5

MANIFEST_KEY = "observations"
_COMPRESSION = {"compression": "gzip", "compression_opts": 6}

Images = Mapping[str, np.ndarray]  # kind (`rgb`, `depth`) -> one start's images [cams, H, W, C]


def file_name(env_id: str) -> str:
    """The image file of a task's starts, beside `<EnvId>.h5`."""
    return f"{env_id}.obs.h5"


def image_sha256(a: np.ndarray) -> str:
    """sha256 of an image array: its dtype, shape and bytes."""
    a = np.ascontiguousarray(a)
    h = hashlib.sha256(f"{a.dtype.str}{list(a.shape)}".encode())
    h.update(a.tobytes())
    return h.hexdigest()


def images_agree(stored: np.ndarray, rendered: np.ndarray) -> bool:
    """A stored image is the render of its start: bitwise, or (another machine's renderer) with at most
    IMAGE_FRACTION of its pixels off by more than IMAGE_LEVELS."""
    if stored.shape != rendered.shape or stored.dtype != rendered.dtype:
        return False
    if np.array_equal(stored, rendered):
        return True
    off = np.abs(stored.astype(np.int32) - rendered.astype(np.int32)) > IMAGE_LEVELS
    return float(off.mean()) <= IMAGE_FRACTION


def add_hint(label: str, mode: str) -> str:
    """The command that (re)renders a set's start images."""
    return f"wmaudit add-observations --set {label} --obs {mode}"


class Observations:
    """A set's start images (its manifest's `observations` entry): each task's file is opened on first use, and
    every image is checked against its sha256 when read."""

    def __init__(self, root: Path, entry: Mapping[str, Any], label: str):
        self.root, self.entry, self.label = root, entry, label
        self._images: dict[tuple[str, int], dict[str, np.ndarray]] = {}
        self._tasks_read: set[str] = set()  # a seed the file lacks does not read it again
        self.files_opened = 0  # a state-only audit opens none

    @property
    def mode(self) -> str:
        return str(self.entry["obs_mode"])

    @property
    def kinds(self) -> tuple[str, ...]:
        return OBS_KINDS[self.mode]

    @functools.cached_property
    def digest(self) -> str:
        """A hash of the entry (file names, cameras, every image's sha256): keys the caches of image models."""
        return hashlib.sha256(json.dumps(self.entry, sort_keys=True).encode()).hexdigest()

    def cameras(self, env_id: str) -> list[str]:
        return list(self._task(env_id)["cameras"])

    def _task(self, env_id: str) -> Mapping[str, Any]:
        files = self.entry["files"]
        if env_id not in files:
            raise AuditSetError(f"{self.label} has no camera observations of {env_id}; add them: "
                                f"{add_hint(self.label, self.mode)}")
        return files[env_id]

    def read(self, env_id: str, seed: int, kinds: Sequence[str]) -> dict[str, np.ndarray]:
        """The images of `kinds` at the start of (task, seed), checked against their hashes."""
        lacking = [k for k in kinds if k not in self.kinds]
        if lacking:
            raise AuditSetError(f"{self.label} has {self.mode} observations, without {', '.join(lacking)}; add "
                                f"them: {add_hint(self.label, 'rgbd')}")
        if (env_id, int(seed)) not in self._images and env_id not in self._tasks_read:
            self._read_task(env_id)
        images = self._images.get((env_id, int(seed)))
        if images is None or not set(kinds) <= set(images):
            raise AuditSetError(f"{self.label} has no camera observations of {env_id} seed {seed}; add them: "
                                f"{add_hint(self.label, self.mode)}")
        return {k: images[k] for k in kinds}

    def _read_task(self, env_id: str) -> None:
        entry = self._task(env_id)
        path = self.root / entry["h5"]
        if not path.is_file():
            raise AuditSetError(f"{path}: file is missing; re-render it: {add_hint(self.label, self.mode)}")
        self.files_opened += 1
        try:
            with h5py.File(path, "r") as f:
                for seed, hashes in entry["images"].items():
                    self._images[(env_id, int(seed))] = self._checked(path, f, int(seed), hashes)
            self._tasks_read.add(env_id)
        except (OSError, KeyError, ValueError) as exc:
            raise AuditSetError(f"{path}: cannot read its images ({exc}); the file is corrupted or truncated: "
                                f"re-render it: {add_hint(self.label, self.mode)}") from exc

    def _checked(self, path: Path, f: h5py.File, seed: int, hashes: Mapping[str, str]) -> dict[str, np.ndarray]:
        group, where = hdf5.member(f, f"seed_{seed}", str(path)), f"{path}: seed_{seed}"
        images = {kind: hdf5.read_dataset(hdf5.member(group, kind, where), f"{where}/{kind}") for kind in hashes}
        for kind, image in images.items():
            if image_sha256(image) != hashes[kind]:
                raise AuditSetError(f"{path}: the {kind} image of seed {seed} does not match its hash (corrupted "
                                    f"or edited); re-render it: {add_hint(self.label, self.mode)}")
        return images

    def verify(self) -> int:
        """Read every image of every task and check its hash; the number of starts checked."""
        for env_id in self.entry["files"]:
            self._read_task(env_id)
        return sum(len(e["images"]) for e in self.entry["files"].values())


def write_task_file(path: Path, images: Mapping[int, Images]) -> dict[str, dict[str, str]]:
    """Write one task's start images atomically (temp file + rename); returns each seed's image hashes."""
    def fill(f: h5py.File) -> None:
        for seed, arrays in sorted(images.items()):
            group = f.create_group(f"seed_{seed}")
            for kind, a in arrays.items():
                group.create_dataset(kind, data=a, chunks=a.shape, **_COMPRESSION)

    with atomic_path(path) as tmp:
        tmp.write_bytes(hdf5.file_bytes(fill))  # built in memory: a full disk is one OSError here
    return {str(seed): {kind: image_sha256(a) for kind, a in arrays.items()} for seed, arrays in sorted(images.items())}


def task_entry(env_id: str, cameras: Sequence[str], shape: Sequence[int], hashes: Mapping[str, Any]) -> dict:
    """A task's part of the manifest entry: its file, cameras, resolution and image hashes."""
    height, width = int(shape[0]), int(shape[1])
    return {"h5": file_name(env_id), "cameras": list(cameras), "height": height, "width": width,
            "images": dict(hashes)}


def carry(entry: Mapping[str, Any] | None, source: Path | None, out: Path,
          tasks: Iterable[str]) -> dict[str, Any] | None:
    """Copy the image files of `tasks` that `entry` lists from the `source` set into `out`; the entry they keep
    (None: no images, e.g. when there is no source to copy them from)."""
    if not entry or source is None:
        return None
    wanted = set(tasks)
    files = {t: e for t, e in entry["files"].items() if t in wanted}
    for task_file in files.values():
        path = source / task_file["h5"]
        if not path.is_file():
            raise AuditSetError(f"{path}: file is missing, so its images cannot be copied along; re-render it: "
                                f"{add_hint(str(source), entry['obs_mode'])}")
        shutil.copy2(path, out / task_file["h5"])
    return {**entry, "files": files} if files else None
