"""RSSM-lite: a GRU deterministic transition with a sampled stochastic latent (prior / posterior), observation
and predicate heads, and a success head. Scoring rolls the prior open-loop from s0, as a planner would."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn
from torch.distributions import Normal

from worldmodel_audit.models.layout import TaskAdapter, TaskLayout
from worldmodel_audit.models.scorer import TorchScorer

MIN_STD = 0.1


def _gaussian(params: torch.Tensor) -> Normal:
    mean, raw = params.chunk(2, dim=-1)
    return Normal(mean, nn.functional.softplus(raw) + MIN_STD)


class RSSMLite(TorchScorer):
    """h_t = GRU(h_{t-1}, [z_{t-1}, a_t]); p(z_t | h_t); q(z_t | h_t, o_t); heads on [h_t, z_t]."""

    def __init__(self, config: dict[str, Any]):
        super().__init__(config)
        layout = TaskLayout.from_json(config["layout"])
        hidden, latent = int(config.get("hidden", 128)), int(config.get("latent", 16))
        self.latent = latent
        self.adapter = TaskAdapter(layout)
        emb = self.adapter.embed.embedding_dim
        width = layout.obs_width
        self.encoder = nn.Sequential(nn.Linear(width + layout.goal_dim + emb, hidden), nn.ELU(),
                                     nn.Linear(hidden, hidden), nn.Tanh())
        self.obs_encoder = nn.Sequential(nn.Linear(width, hidden), nn.ELU())
        self.cell = nn.GRUCell(latent + layout.action_dim + emb, hidden)
        self.prior = nn.Sequential(nn.Linear(hidden, hidden), nn.ELU(), nn.Linear(hidden, 2 * latent))
        self.posterior = nn.Sequential(nn.Linear(2 * hidden, hidden), nn.ELU(), nn.Linear(hidden, 2 * latent))
        feat = hidden + latent
        self.obs_head = nn.Sequential(nn.Linear(feat, hidden), nn.ELU(), nn.Linear(hidden, width))
        self.predicate_head = nn.Linear(feat, len(layout.predicate_names))
        self.success_head = nn.Sequential(nn.Linear(feat, hidden), nn.ELU(), nn.Linear(hidden, 1))

    def _start(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor) -> tuple[torch.Tensor, ...]:
        emb = self.adapter.embed(task)
        h = self.encoder(torch.cat([self.adapter.normalise(obs0, task), goal, emb], dim=-1))
        return emb, h, torch.zeros(obs0.shape[0], self.latent, device=obs0.device)

    def rollout(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor,
                obs: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Open-loop with the prior mean (obs None) or filtered with sampled posteriors (obs [B, H+1, W])."""
        emb, h, z = self._start(task, obs0, goal)
        targets = self.adapter.normalise(obs[:, 1:], task) if obs is not None else None
        feats, priors, posts = [], [], []
        for t in range(actions.shape[1]):
            h = self.cell(torch.cat([z, actions[:, t], emb], dim=-1), h)
            prior = _gaussian(self.prior(h))
            if targets is None:
                z = prior.mean
            else:
                post = _gaussian(self.posterior(torch.cat([h, self.obs_encoder(targets[:, t])], dim=-1)))
                z = post.rsample()
                priors.append(prior)
                posts.append(post)
            feats.append(torch.cat([h, z], dim=-1))
        f = torch.stack(feats, dim=1)
        out = {"obs_pred": self.obs_head(f), "predicate_logits": self.predicate_head(f),
               "success_logit": self.success_head(f[:, -1]).squeeze(-1)}
        if targets is not None:
            out["priors"], out["posteriors"] = priors, posts
        return out

    def forward(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                actions: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.rollout(task, obs0, goal, actions)


def build(config: dict[str, Any]) -> RSSMLite:
    return RSSMLite(config)
