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
    return Normal(mean, nn.functional.softplus(raw) + MIN_STD, validate_args=False)


def _sample(params: torch.Tensor) -> torch.Tensor:
    """A reparameterised draw from the Gaussian `params` encode (what `_gaussian(params).rsample()` gives)."""
    mean, raw = params.chunk(2, dim=-1)
    return mean + (nn.functional.softplus(raw) + MIN_STD) * torch.randn_like(mean)


def _steps(sequence: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """A [B, T, ...] sequence's steps. unbind, not `[:, t]`: indexing one step out costs the backward pass a
    zero-filled copy of the whole sequence at every step (10 % of a training step); unbind's stacks them once."""
    return sequence.unbind(1)


def _cell_inputs(actions: torch.Tensor, emb: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """Each step's action with the task embedding, the GRU's input beside z_{t-1}."""
    return _steps(torch.cat([actions, emb[:, None].expand(-1, actions.shape[1], -1)], dim=-1))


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
                obs: torch.Tensor | None = None, filtered: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """Roll rows open-loop on the prior mean, or (rows where `filtered`, given `obs` [B, H+1, W]) filtered on
        sampled posteriors; one batched loop serves both, so training runs each step's cell once."""
        emb, h, z = self._start(task, obs0, goal)
        rows = torch.zeros(0, dtype=torch.long)
        if obs is not None:
            rows = torch.arange(len(task)) if filtered is None else filtered.nonzero().squeeze(-1)
            evidence = self.obs_encoder(self.adapter.normalise(obs[rows, 1:], task[rows]))
        inputs = _cell_inputs(actions, emb)
        evidence_at = _steps(evidence) if len(rows) else ()
        feats, priors, posts = [], [], []
        for t in range(actions.shape[1]):
            h = self.cell(torch.cat([z, inputs[t]], dim=-1), h)
            prior = self.prior(h)
            z = prior[:, : self.latent]
            if len(rows):
                post = self.posterior(torch.cat([h[rows], evidence_at[t]], dim=-1))
                z = z.index_copy(0, rows, _sample(post))
                priors.append(prior[rows])
                posts.append(post)
            feats.append(torch.cat([h, z], dim=-1))
        f = torch.stack(feats, dim=1)
        out = {"obs_pred": self.obs_head(f), "predicate_logits": self.predicate_head(f),
               "success_logit": self.success_head(f[:, -1]).squeeze(-1)}
        if len(rows):
            out["priors"], out["posteriors"] = _gaussian(torch.stack(priors, 1)), _gaussian(torch.stack(posts, 1))
        return out

    def forward(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                actions: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.rollout(task, obs0, goal, actions)

    def head_logit(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                   actions: torch.Tensor) -> torch.Tensor:
        """The success logit of the open-loop prior rollout alone (what scoring needs): the same numbers as
        `forward(...)["success_logit"]`, without the observation and predicate heads on every step."""
        emb, h, z = self._start(task, obs0, goal)
        inputs = _cell_inputs(actions, emb)
        for t in range(actions.shape[1]):
            h = self.cell(torch.cat([z, inputs[t]], dim=-1), h)
            z = self.prior(h)[:, : self.latent]
        return self.success_head(torch.cat([h, z], dim=-1)).squeeze(-1)


def build(config: dict[str, Any]) -> RSSMLite:
    return RSSMLite(config)
