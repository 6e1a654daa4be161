"""The model protocol: what a planner-facing scorer sees (Batch), offers (WorldModel), how it is held (LoadedModel)."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from worldmodel_audit.core.defaults import OBS_KINDS


@dataclass(frozen=True)
class Batch:
    """Candidates of one task: what a planner-facing scorer q(s0, g, a_{0:H}) sees."""

    env_id: str
    seeds: np.ndarray  # int64 [B]
    obs0: np.ndarray  # float32 [B, D]: the state observation after reset(seed)
    goal: np.ndarray  # float32 [B, G]
    actions: np.ndarray  # float32 [B, H, A]
    rgb0: np.ndarray | None = None  # uint8 [B, cams, H, W, 3]: the task's sensor cameras at s0 (image models only)
    depth0: np.ndarray | None = None  # int16 [B, cams, H, W, 1], millimetres (models that observe depth)

    def __len__(self) -> int:
        return int(self.seeds.shape[0])


SCORE_KINDS = ("probability", "objective")
OBSERVATION_KINDS = OBS_KINDS["rgbd"]  # what a model may declare it `observes`, beside the state observation


@runtime_checkable
class WorldModel(Protocol):
    """Anything with `score(batch) -> float array [B]` (or [B, 1]): higher means the planner prefers the plan.

    Optional attributes: `tasks` (env ids it supports; the audit covers those tasks of the set), `score_kind`
    (`probability`, the default: success probabilities in [0, 1]; `objective`: any real-valued planner objective,
    e.g. a predicted return or a negative goal distance), `content_hash` (a string that changes whenever its
    scores may change; enables the score cache for code-defined models), and `score_and_grad(batch) -> (scores [B],
    grads [B, H, A])` with `differentiable = True` (the gradient of the score, or of any strictly increasing function
    of it, with respect to the actions; the gradient planner needs it), and `observes`: a tuple of `rgb` and
    `depth`, the camera images at s0 it reads (`Batch.rgb0`, `Batch.depth0`; left None for models without it, so a
    state-only audit reads no image). The set must carry them (`wmaudit add-observations --set SET --obs rgb`).
    `control_mode`: the ManiSkill control mode of the actions it was trained on (e.g. `pd_joint_pos`); a model that
    declares one is audited only on sets whose actions are in that mode (`wmaudit convert`).
    `closed_loop`: False for a model that cannot condition on mid-episode states (closed-loop MPC gives it the
    current simulator observation as `obs0` and the remaining steps of the horizon as `actions`); the closed-loop
    audit refuses it.
    """

    def score(self, batch: Batch) -> np.ndarray: ...


@dataclass(frozen=True)
class LoadedModel:
    """A model with the spec it came from and the hash that keys its cached scores."""

    model: Any
    spec: str
    content_hash: str | None  # None: the scores may change without notice, so they are never cached
    timeout: float | None = None  # seconds one scoring call may take (None: no limit)

    @property
    def tasks(self) -> Collection[str] | None:
        tasks = getattr(self.model, "tasks", None)
        return None if tasks is None else tuple(tasks)

    @property
    def observes(self) -> tuple[str, ...]:
        """The camera images at s0 the model reads (`rgb`, `depth`); () for a state-only model."""
        return tuple(getattr(self.model, "observes", None) or ())

    @property
    def control_mode(self) -> str | None:
        """The control mode of the actions the model takes, where it declares one."""
        mode = getattr(self.model, "control_mode", None)
        return None if mode is None else str(mode)

    @property
    def closed_loop(self) -> bool:
        """The model plans from mid-episode states (True unless it declares `closed_loop = False`)."""
        return getattr(self.model, "closed_loop", True) is not False

    @property
    def probabilities(self) -> bool:
        """The scores are success probabilities (raw FSR at 0.5 is defined, [0, 1] is enforced)."""
        return getattr(self.model, "score_kind", "probability") == "probability"
