"""A user's own small torch world model, as a lab would write it: forward(obs0, goal, actions) -> probability."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

OBS_WIDTH = 48  # the widest task's state observation (StackCube-v1); narrower ones are zero-padded


class TinyWorldModel(nn.Module):
    def __init__(self, hidden: int = 16):
        super().__init__()
        self.width = OBS_WIDTH
        self.encode = nn.Linear(OBS_WIDTH + 3 + 4 + 40, hidden)
        self.head = nn.Linear(hidden, 1)

    def forward(self, obs0: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        obs = F.pad(obs0, (0, self.width - obs0.shape[1]))
        x = torch.cat([obs, goal, actions.mean(dim=1), actions[:, -10:].flatten(1)], dim=1)
        return torch.sigmoid(self.head(torch.tanh(self.encode(x))))  # [B, 1], as many models return
