"""Provenance: which library versions a record (an audit set, a counterexample) was made with."""

from __future__ import annotations

import sys
from importlib.metadata import PackageNotFoundError, version

from worldmodel_audit.core.version import __version__

TRACKED_DISTRIBUTIONS = ("mani_skill", "sapien", "torch", "numpy", "h5py")


def library_versions(extra: tuple[str, ...] = ()) -> dict[str, str]:
    """Versions of the libraries whose behaviour a record depends on (plus `extra` distributions)."""
    out = {"worldmodel_audit": __version__, "python": sys.version.split()[0]}
    for dist in (*TRACKED_DISTRIBUTIONS, *extra):
        try:
            out[dist] = version(dist)
        except PackageNotFoundError:
            out[dist] = "not installed"
    return out
