"""Writing an audit set: every task's trajectory pair and the manifest, into a temp folder swapped into place."""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from worldmodel_audit.core.errors import AuditSetError
from worldmodel_audit.dataset import hdf5, observations, outputs
from worldmodel_audit.dataset.format import AUDIT_SET_SCHEMA, content_hash, data_sha256
from worldmodel_audit.dataset.outputs import require_replaceable
from worldmodel_audit.dataset.paths import MANIFEST

_COMPRESSION = {"compression": "gzip", "compression_opts": 6, "shuffle": True}
_MIN_COMPRESSED_BYTES = 1024


def trajectory_json(env_id: str, env_kwargs: Mapping[str, Any], max_episode_steps: int,
                    episodes: list[dict]) -> dict[str, Any]:
    """The `<EnvId>.json` document in ManiSkill's trajectory layout."""
    return {"env_info": {"env_id": env_id, "env_kwargs": dict(env_kwargs), "max_episode_steps": max_episode_steps},
            "commit_info": None, "source_type": "worldmodel-audit",
            "source_desc": "simulator-verified paired action-intervention contrast units", "episodes": episodes}


def _write_h5(path: Path, trajectories: Iterable[tuple[int, Mapping[str, np.ndarray]]]) -> None:
    # HDF5 1.10+ object headers and single-chunk indexes: half the size of the default (1.8-compatible) layout.
    def fill(f: h5py.File) -> None:
        for episode_id, arrays in trajectories:
            group = f.create_group(f"traj_{episode_id}")
            for key, a in arrays.items():
                kw = _COMPRESSION if a.nbytes >= _MIN_COMPRESSED_BYTES else {}
                group.create_dataset(key, data=a, **kw)

    path.write_bytes(hdf5.file_bytes(fill))  # built in memory: a full disk is one OSError here


def _write_json(path: Path, obj: Any) -> None:
    path.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")


def write(out: str | os.PathLike, manifest: dict[str, Any],
          tasks: Mapping[str, tuple[dict[str, Any], list[tuple[dict, Mapping[str, np.ndarray]]]]],
          observations_from: Path | None = None) -> Path:
    """Write a complete set atomically: into a sibling temp dir, then swapped into place (`outputs`: one writer
    at a time, files in the folder that are not the set's kept, a full disk one error with `out` as it was).

    `tasks` maps env id -> (env_info document without episodes, [(episode meta, arrays)]). Episode metas
    get their `data_sha256`; the manifest gets `files`, `schema` and the `content_hash`. The manifest's start images
    (`observations`) are kept only with `observations_from`, the set whose image files are copied along.
    """
    out = Path(out)
    with outputs.writing(out):
        require_replaceable(out)
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f"{outputs.temp_prefix(out)}{os.getpid()}-", dir=out.parent))
        try:
            _write_into(tmp, out, manifest, tasks, observations_from)
        except OSError as exc:
            shutil.rmtree(tmp, ignore_errors=True)
            raise AuditSetError(f"cannot write the set {out} ({exc.strerror or exc}); {out} is as it was") from exc
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
    return out


def _write_into(tmp: Path, out: Path, manifest: dict[str, Any],
                tasks: Mapping[str, tuple[dict[str, Any], list[tuple[dict, Mapping[str, np.ndarray]]]]],
                observations_from: Path | None) -> None:
    """Write the set into the temp folder `tmp`, then swap it in for `out`."""
    os.chmod(tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; a set is as readable as any folder the user makes
    all_episodes: dict[str, list[dict]] = {}
    files = {}
    for env_id, (doc, items) in tasks.items():
        metas = []
        for meta, arrays in items:
            metas.append({**meta, "data_sha256": data_sha256(arrays)})
        _write_h5(tmp / f"{env_id}.h5", ((m["episode_id"], a) for m, (_, a) in zip(metas, items, strict=True)))
        _write_json(tmp / f"{env_id}.json", {**doc, "episodes": metas})
        all_episodes[env_id] = metas
        files[env_id] = {"h5": f"{env_id}.h5", "json": f"{env_id}.json", "episodes": len(metas)}
    manifest = {"schema": AUDIT_SET_SCHEMA, **manifest, "files": files}
    images = observations.carry(manifest.pop(observations.MANIFEST_KEY, None), observations_from, tmp, files)
    manifest.update({observations.MANIFEST_KEY: images} if images else {})
    manifest["content_hash"] = content_hash(manifest, all_episodes)
    _write_json(tmp / MANIFEST, manifest)  # written last: a set without it never loads
    outputs.keep_foreign(out, tmp)
    outputs.swap_into_place(tmp, out)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask
