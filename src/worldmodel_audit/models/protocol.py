"""The model protocol: what a planner-facing scorer sees (Batch), offers (WorldModel), how it is held (LoadedModel)."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np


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
    content_hash: str | None  # None: the scores may change without notice, so they are never cached

    @property
    def tasks(self) -> Collection[str] | None:
        tasks = getattr(self.model, "tasks", None)
        return None if tasks is None else tuple(tasks)
