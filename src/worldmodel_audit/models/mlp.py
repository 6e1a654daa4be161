"""A small MLP success scorer over (s0, g, a_{0:H}): a baseline architecture for the checkpoint format."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from worldmodel_audit.models.protocol import Batch


class MLPScorer(nn.Module):
    """Per-task input layers into a shared trunk; one success logit per candidate."""

    closed_loop = False  # it takes whole-horizon plans only, so it cannot plan the rest of an episode

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = config
        hidden = int(config.get("hidden", 64))
        self.inputs = nn.ModuleDict({
            _key(env_id): nn.Linear(d["obs_dim"] + d["goal_dim"] + d["horizon"] * d["action_dim"], hidden)
            for env_id, d in config["tasks"].items()})
        self.trunk = nn.Sequential(nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))

    @property
    def tasks(self) -> tuple[str, ...]:
        return tuple(self.config["tasks"])

    def logits(self, env_id: str, obs0: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        x = torch.cat([obs0, goal, actions.flatten(1)], dim=1)
        return self.trunk(self.inputs[_key(env_id)](x)).squeeze(1)

    @torch.no_grad()
    def score(self, batch: Batch) -> np.ndarray:
        self.eval()
        z = self.logits(batch.env_id, *(torch.from_numpy(x) for x in (batch.obs0, batch.goal, batch.actions)))
        return torch.sigmoid(z).numpy().astype(np.float64)


def _key(env_id: str) -> str:
    return env_id.replace("-", "_").replace(".", "_")


def build(config: dict[str, Any]) -> MLPScorer:
    return MLPScorer(config)
