"""The WorldModel face of a reference torch model: batches in, success scores out (open-loop from s0)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from worldmodel_audit.core.defaults import SOURCE_CONTROL_MODE
from worldmodel_audit.models.plan_prior import PlanPrior
from worldmodel_audit.models.protocol import Batch


class TorchScorer(nn.Module):
    """Base for reference models: `forward(task, obs0, goal, actions) -> {"success_logit": [B], ...}`."""

    score_kind = "probability"

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = config
        self.plan_prior = PlanPrior(config["plan_prior"]) if "plan_prior" in config else None

    def attach_plan_prior(self, prior: PlanPrior) -> None:
        """Score with the trust region of `prior` from now on (its config travels in the checkpoint's)."""
        self.config = {**self.config, "plan_prior": prior.config}
        self.plan_prior = prior

    @property
    def tasks(self) -> tuple[str, ...]:
        return self.adapter.layout.tasks

    @property
    def control_mode(self) -> str:
        """The control mode of the actions it was trained on: a converted set's, else the tasks' own."""
        return str(self.config.get("control_mode", SOURCE_CONTROL_MODE))

    def batch_tensors(self, batch: Batch) -> tuple[torch.Tensor, ...]:
        width = self.adapter.layout.action_dim
        if batch.actions.shape[-1] != width:
            raise ValueError(f"the checkpoint takes {width}-dim {self.control_mode} actions, the batch has "
                             f"{batch.actions.shape[-1]}-dim ones (a set in another control mode?)")
        task = torch.full((len(batch),), self.adapter.layout.task_index(batch.env_id), dtype=torch.long)
        obs0 = torch.from_numpy(self.adapter.pad(batch.env_id, batch.obs0))
        return task, obs0, torch.from_numpy(batch.goal), torch.from_numpy(batch.actions)

    differentiable = True

    def score_and_grad(self, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
        """Success probabilities [B] and the gradient of the success logit (same argmax, no saturation) with
        respect to the actions [B, H, A]."""
        self.eval()
        task, obs0, goal, actions = self.batch_tensors(batch)
        actions = actions.clone().requires_grad_(True)
        with torch.enable_grad():
            logits = self.success_logit(task, obs0, goal, actions)
            (grad,) = torch.autograd.grad(logits.sum(), actions)
        return torch.sigmoid(logits).detach().double().numpy(), grad.double().numpy()

    def success_logit(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                      actions: torch.Tensor) -> torch.Tensor:
        """The success logit [B] the model scores with: its head's, less the plan prior's penalty if it has one."""
        z = self.head_logit(task, obs0, goal, actions)
        return z if self.plan_prior is None else z - self.plan_prior.penalty(task, obs0, goal, actions)

    def head_logit(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                   actions: torch.Tensor) -> torch.Tensor:
        """The success head's logit [B]; models override it with a path that skips their other heads."""
        return self(task, obs0, goal, actions)["success_logit"]

    @torch.no_grad()
    def score(self, batch: Batch) -> np.ndarray:
        self.eval()
        return torch.sigmoid(self.success_logit(*self.batch_tensors(batch))).double().numpy()
