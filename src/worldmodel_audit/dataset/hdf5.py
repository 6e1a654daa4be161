"""HDF5 as the set reads and writes it: nothing read comes from another file, nothing is larger than it says, and a
write that fails (a full disk) is one OSError.

HDF5 can store a dataset's bytes in any file (external storage), map it onto datasets of other files (virtual
datasets) and link to them (external and soft links); a set's files need none of these, so a dataset or link that
reads elsewhere is refused, as is one that declares more than `MAX_ARRAY_BYTES`. Files are built in memory and
written with one plain write, so HDF5 itself never meets a failing disk.
"""

from __future__ import annotations

import io
from collections.abc import Callable, Iterator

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
    nbytes = int(np.prod(ds.shape or (), dtype=np.float64)) * ds.dtype.itemsize
    if nbytes > MAX_ARRAY_BYTES:
        raise AuditSetError(f"{where}: declares shape {ds.shape} ({nbytes / 2**30:.3g} GiB), more than the "
                            f"{MAX_ARRAY_BYTES / 2**30:.3g} GiB a set's dataset may hold (corrupted or crafted)")
    return ds[()]


def read_group(group: h5py.Group, where: str, prefix: str = "") -> Iterator[tuple[str, np.ndarray]]:
    """Every dataset below `group` as (slash-separated name, values), each checked as `read_dataset` does."""
    for key in group:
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
