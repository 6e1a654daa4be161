"""GRU world model: s0 and g set the initial state, a GRU runs over the actions open-loop, with
next-observation and success heads."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from worldmodel_audit.models.layout import TaskAdapter, TaskLayout
from worldmodel_audit.models.scorer import TorchScorer


class GRUWorldModel(TorchScorer):
    """q(s0, g, a_{0:H}) = σ(success head of the GRU state after the last action)."""

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        layout = TaskLayout.from_json(config["layout"])
        hidden = int(config.get("hidden", 128))
        self.adapter = TaskAdapter(layout)
        in_dim = layout.obs_width + layout.goal_dim + self.adapter.embed.embedding_dim
        self.encoder = nn.Sequential(nn.Linear(in_dim, hidden), nn.ELU(), nn.Linear(hidden, hidden), nn.Tanh())
        self.rnn = nn.GRU(layout.action_dim + self.adapter.embed.embedding_dim, hidden, batch_first=True)
        self.obs_head = nn.Linear(hidden, layout.obs_width)
        self.success_head = nn.Sequential(nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, 1))

    def forward(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor,
                obs: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        emb = self.adapter.embed(task)
        h0 = self.encoder(torch.cat([self.adapter.normalise(obs0, task), goal, emb], dim=-1))
        steps = torch.cat([actions, emb[:, None].expand(-1, actions.shape[1], -1)], dim=-1)
        hs, _ = self.rnn(steps, h0[None].contiguous())
        return {"obs_pred": self.obs_head(hs), "success_logit": self.success_head(hs[:, -1]).squeeze(-1)}


def build(config: dict[str, Any]) -> GRUWorldModel:
    return GRUWorldModel(config)
