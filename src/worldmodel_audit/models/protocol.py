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


SCORE_KINDS = ("probability", "objective")


@runtime_checkable
class WorldModel(Protocol):
    """Anything with `score(batch) -> float array [B]` (or [B, 1]): higher means the planner prefers the plan.

    Optional attributes: `tasks` (env ids it supports; the audit covers those tasks of the set), `score_kind`
    (`probability`, the default: success probabilities in [0, 1]; `objective`: any real-valued planner objective,
    e.g. a predicted return or a negative goal distance), `content_hash` (a string that changes whenever its
    scores may change; enables the score cache for code-defined models), and `score_and_grad(batch) -> (scores [B],
    grads [B, H, A])` with `differentiable = True` (the gradient of the score, or of any strictly increasing function
    of it, with respect to the actions; the gradient planner needs it).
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

    @property
    def probabilities(self) -> bool:
        """The scores are success probabilities (raw FSR at 0.5 is defined, [0, 1] is enforced)."""
        return getattr(self.model, "score_kind", "probability") == "probability"
