"""How one checkpoint covers several tasks: observations padded to the widest task, a task embedding,
predicates in one union vector with a per-task mask, and per-task observation normalisation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn

STD_FLOOR = 0.05


@dataclass(frozen=True)
class TaskLayout:
    """Shapes shared by every task of a checkpoint (stored in its JSON config)."""

    tasks: tuple[str, ...]
    obs_dims: tuple[int, ...]
    predicates: tuple[tuple[str, ...], ...]  # predicate names per task
    goal_dim: int = 3
    action_dim: int = 4
    horizon: int = 50

    def __post_init__(self) -> None:
        n = len(self.tasks)
        if len(set(self.tasks)) != n or not n == len(self.obs_dims) == len(self.predicates):
            raise ValueError("the task layout needs distinct tasks and one obs width and predicate list per task")

    @property
    def obs_width(self) -> int:
        return max(self.obs_dims)

    @property
    def predicate_names(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(n for names in self.predicates for n in names))

    def task_index(self, env_id: str) -> int:
        if env_id not in self.tasks:
            raise KeyError(f"checkpoint covers {', '.join(self.tasks)}, not {env_id}")
        return self.tasks.index(env_id)

    def to_json(self) -> dict[str, Any]:
        return {"tasks": list(self.tasks), "obs_dims": list(self.obs_dims),
                "predicates": [list(p) for p in self.predicates], "goal_dim": self.goal_dim,
                "action_dim": self.action_dim, "horizon": self.horizon}

    @classmethod
    def from_json(cls, d: dict[str, Any]) -> TaskLayout:
        return cls(tuple(d["tasks"]), tuple(d["obs_dims"]), tuple(tuple(p) for p in d["predicates"]),
                   d.get("goal_dim", 3), d.get("action_dim", 4), d.get("horizon", 50))

    def predicate_mask(self) -> np.ndarray:
        """[tasks, predicates] bool: which union predicates each task has."""
        names = self.predicate_names
        return np.array([[n in task_preds for n in names] for task_preds in self.predicates], dtype=bool)

    def obs_mask(self) -> np.ndarray:
        """[tasks, obs_width] bool: which padded observation entries are real."""
        return np.arange(self.obs_width)[None, :] < np.array(self.obs_dims)[:, None]


class TaskAdapter(nn.Module):
    """Normalises and pads observations per task; embeds the task id."""

    def __init__(self, layout: TaskLayout, embed_dim: int = 8):
        super().__init__()
        self.layout = layout
        width = layout.obs_width
        self.register_buffer("obs_mean", torch.zeros(len(layout.tasks), width))
        self.register_buffer("obs_std", torch.ones(len(layout.tasks), width))
        self.register_buffer("obs_mask", torch.from_numpy(layout.obs_mask()).float())
        self.register_buffer("pred_mask", torch.from_numpy(layout.predicate_mask()).float())
        self.embed = nn.Embedding(len(layout.tasks), embed_dim)

    def set_statistics(self, mean: np.ndarray, std: np.ndarray) -> None:
        self.obs_mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        # A floor keeps near-constant entries (e.g. a resting cube's height) from exploding off-distribution.
        self.obs_std.copy_(torch.as_tensor(np.maximum(std, STD_FLOOR), dtype=torch.float32))

    def normalise(self, obs: torch.Tensor, task: torch.Tensor) -> torch.Tensor:
        """obs [B, ..., width] padded -> normalised, zero outside the task's real dims."""
        shape = (obs.shape[0],) + (1,) * (obs.dim() - 2) + (obs.shape[-1],)
        mean, std, mask = (x[task].view(shape) for x in (self.obs_mean, self.obs_std, self.obs_mask))
        return (obs - mean) / std * mask

    def pad(self, env_id: str, obs: np.ndarray) -> np.ndarray:
        """[..., D_task] -> [..., obs_width] with zeros."""
        want = self.layout.obs_dims[self.layout.task_index(env_id)]
        if obs.shape[-1] != want:
            raise ValueError(f"the checkpoint's layout gives {env_id} {want} observation entries, the batch has "
                             f"{obs.shape[-1]}: the layout does not match this task (tasks listed in another order?)")
        out = np.zeros((*obs.shape[:-1], self.layout.obs_width), dtype=np.float32)
        out[..., : obs.shape[-1]] = obs
        return out
