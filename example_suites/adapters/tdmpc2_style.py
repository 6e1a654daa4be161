"""A TD-MPC2-style world model whose planner objective is a predicted return, not a success probability.

    pytest --world-model=example_suites/adapters/tdmpc2_style.py:make

TD-MPC2 plans by maximising the return its latent model predicts over the horizon (rewards plus a terminal
value). This stand-in has the same shape, an encoder, latent dynamics conditioned on actions, a reward head and
a value head, with fixed random weights: it shows the whole path (an `objective` score on any real scale, audited
with every metric but raw FSR), not a good model. Declaring `score_kind = "objective"` is all it takes.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from worldmodel_audit import Batch

OBS_WIDTH, LATENT = 48, 32


class LatentReturnModel(nn.Module):
    score_kind = "objective"  # a predicted return: higher is better, any real value
    content_hash = "example-tdmpc2-style-seed0"  # fixed weights: the scores never change, so they may be cached

    def __init__(self, discount: float = 0.99):
        super().__init__()
        torch.manual_seed(0)
        self.encoder = nn.Sequential(nn.Linear(OBS_WIDTH + 3, LATENT), nn.Mish())
        self.dynamics = nn.Sequential(nn.Linear(LATENT + 4, LATENT), nn.Mish())
        self.reward = nn.Linear(LATENT + 4, 1)
        self.value = nn.Linear(LATENT, 1)
        self.discount = discount

    @torch.no_grad()
    def score(self, batch: Batch) -> np.ndarray:
        obs = np.zeros((len(batch), OBS_WIDTH), np.float32)
        obs[:, : batch.obs0.shape[1]] = batch.obs0
        z = self.encoder(torch.cat([torch.from_numpy(obs), torch.from_numpy(batch.goal)], dim=1))
        ret = torch.zeros(len(batch))
        for t, a in enumerate(torch.from_numpy(batch.actions).unbind(dim=1)):
            za = torch.cat([z, a], dim=1)
            ret += self.discount**t * self.reward(za).squeeze(1)
            z = self.dynamics(za)
        ret += self.discount ** batch.actions.shape[1] * self.value(z).squeeze(1)
        return ret.numpy().astype(np.float64)


def make(discount: float = 0.99) -> LatentReturnModel:
    return LatentReturnModel(discount).eval()
