"""Progress bars: one switch for every stage (None = tqdm's default: shown on a terminal)."""

from __future__ import annotations

import sys
from collections.abc import Iterable
from typing import Any

from tqdm import tqdm


def progress_bar(iterable: Iterable[Any] | None = None, *, desc: str, unit: str, total: int | None = None,
                 enabled: bool | None = None, initial: int = 0) -> tqdm:
    """A tqdm bar on stderr; `enabled` True/False forces it on/off, None shows it only on a terminal."""
    return tqdm(iterable, total=total, desc=desc, unit=unit, initial=initial, file=sys.stderr, dynamic_ncols=True,
                disable=None if enabled is None else not enabled)
