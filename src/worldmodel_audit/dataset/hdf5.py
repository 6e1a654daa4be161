"""HDF5 as the set reads and writes it: nothing read comes from another file, nothing is larger than it says, and a
write that fails (a full disk) is one OSError.

HDF5 can store a dataset's bytes in any file (external storage), map it onto datasets of other files (virtual
datasets) and link to them (external and soft links); a set's files need none of these, so a dataset or link that
reads elsewhere is refused, as is one that declares more than `MAX_ARRAY_BYTES`. Files are built in memory and
written with one plain write, so HDF5 itself never meets a failing disk.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator, Sequence

import h5py
import numpy as np

from worldmodel_audit.core.defaults import MAX_ARRAY_BYTES
from worldmodel_audit.core.errors import AuditSetError


def member(group: h5py.Group, key: str, where: str) -> h5py.Group | h5py.Dataset:
    """`group[key]`, refused when it is a link (to another file, or soft) rather than an object of this file."""
    link = group.get(key, getlink=True)
    if link is None:
        raise KeyError(key)
    if not isinstance(link, h5py.HardLink):
        raise AuditSetError(f"{where}/{key}: refused: a {type(link).__name__} reads what it points to, not data of "
                            "this file")
    return group[key]


def read_dataset(ds: h5py.Dataset, where: str) -> np.ndarray:
    """A dataset's values, once it is known to hold its own bytes in this file and to be of a sane size."""
    if ds.is_virtual:
        raise AuditSetError(f"{where}: refused: a virtual dataset reads other files")
    if ds.external:
        raise AuditSetError(f"{where}: refused: its external storage reads {ds.external[0][0]!r}, not this file")
    nbytes = _nbytes(ds.shape, ds.dtype)
    if nbytes > MAX_ARRAY_BYTES:
        raise AuditSetError(f"{where}: declares shape {ds.shape} ({nbytes / 2**30:.3g} GiB), more than the "
                            f"{MAX_ARRAY_BYTES / 2**30:.3g} GiB a set's dataset may hold (corrupted or crafted)")
    return ds[()]


def _nbytes(shape: tuple[int, ...] | None, dtype: np.dtype) -> int:
    """The bytes a dataset of `shape` declares (a float product: a crafted shape cannot overflow it)."""
    return int(np.prod(shape or (), dtype=np.float64)) * dtype.itemsize


def _plain_dataset(gid: h5py.h5g.GroupID, key: bytes) -> tuple[h5py.h5d.DatasetID, tuple[int, ...]] | None:
    """The dataset a hard link `key` of `gid` names and its shape, when it holds its own bytes, of a sane size and a
    fixed-size dtype; None for anything else (which `member` and `read_dataset` then refuse, or read, as they do)."""
    if gid.links.get_info(key).type != h5py.h5l.TYPE_HARD:
        return None
    try:
        ds = h5py.h5d.open(gid, key)
    except (KeyError, ValueError, TypeError):  # a group or a named type, not a dataset
        return None
    plist, shape = ds.get_create_plist(), ds.get_space().shape
    nbytes = _nbytes(shape, ds.dtype) if shape is not None else 0
    plain = (shape is not None and ds.dtype.kind not in "OV" and plist.get_layout() != h5py.h5d.VIRTUAL
             and plist.get_external_count() == 0 and 0 < nbytes <= MAX_ARRAY_BYTES)
    return (ds, shape) if plain else None


def read_present(group: h5py.Group, names: Sequence[str], where: str) -> dict[str, np.ndarray]:
    """Those of the datasets `names` that `group` has, with `read_dataset`'s checks and refusals, read through
    h5py's low-level calls: a set's thousands of small arrays load in a third of the high-level calls' time."""
    arrays = {}
    for name in names:
        key = name.encode()
        if not group.id.links.exists(key):
            continue
        ds = _plain_dataset(group.id, key)
        # a link, external or virtual storage, an oversized or odd dataset: the checked path
        arrays[name] = _values(ds) if ds is not None else read_dataset(member(group, name, where), f"{where}/{name}")
    return arrays


def _values(plain: tuple[h5py.h5d.DatasetID, tuple[int, ...]]) -> np.ndarray:
    """A plain dataset's values as `Dataset[()]` gives them (a scalar dataset: a numpy scalar)."""
    ds, shape = plain
    values = np.empty(shape, ds.dtype)
    ds.read(h5py.h5s.ALL, h5py.h5s.ALL, values)
    return values[()] if values.ndim == 0 else values


def read_group(group: h5py.Group, where: str, prefix: str = "") -> Iterator[tuple[str, np.ndarray]]:
    """Every dataset below `group` as (slash-separated name, values), each checked as `read_dataset` does."""
    for key in group:
        ds = _plain_dataset(group.id, key.encode())
        if ds is not None:
            yield f"{prefix}{key}", _values(ds)
            continue
        item = member(group, key, where)
        if isinstance(item, h5py.Group):
            yield from read_group(item, f"{where}/{key}", f"{prefix}{key}/")
        else:
            yield f"{prefix}{key}", read_dataset(item, f"{where}/{key}")


def file_bytes(fill: Callable[[h5py.File], None]) -> bytes:
    """An HDF5 file built in memory by `fill` (1.10+ object headers, creation order tracked), as bytes."""
    buffer = io.BytesIO()
    with h5py.File(buffer, "w", libver=("v110", "latest"), track_order=True) as f:
        fill(f)
    return buffer.getvalue()
