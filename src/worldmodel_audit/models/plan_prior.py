"""A Gaussian-process prior over the verified-successful plan given the start: the planner-conservative trust region.

Per task, a GP with an RBF kernel on the standardised start (obs0, goal) regresses the a⁺ of the training starts.
A plan a from start s is penalised ½·relu(d² − r₀²) with d² = ‖a − μ(s)‖² / (c²·(v(s) + noise)): nothing inside
the χ²_D ball of r₀² = D + q·√(2D) (D = H·A), fast growth outside it. On a training start μ is its a⁺ and v ≈ 0, so
the ball shrinks to the data; away from the data it widens as the GP's uncertainty does. The lengthscale and the
scale c² come from the GP's closed-form leave-one-out predictions on the training starts (no other split): c² makes
the ball hold 98 % of the held-out a⁺ (split-conformal), so a new start's a⁺ is inside its ball as often.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from worldmodel_audit.core.defaults import PLAN_PRIOR_COVERAGE as COVERAGE
from worldmodel_audit.core.defaults import PLAN_PRIOR_LENGTHSCALES as LENGTHSCALES
from worldmodel_audit.core.defaults import PLAN_PRIOR_NOISE as NOISE
from worldmodel_audit.core.defaults import PLAN_PRIOR_QUANTILE as QUANTILE

MAX_SIZE = 20_000  # starts per task, features or plan entries a checkpoint's prior may declare (memory)


def start_features(obs0: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """What the prior reads of a start: obs0 (padded) then the goal, [B, F] in float64."""
    return torch.cat([obs0, goal], -1).double()


@dataclass(frozen=True)
class Starts:
    """One task's training starts as the prior sees them: features [N, F] (obs0 then goal) and plans [N, H, A]."""

    features: torch.Tensor
    plans: torch.Tensor


class TaskPrior(nn.Module):
    """One task's GP: standardisation, training inputs, Cholesky factor, weights, lengthscale and scale c²."""

    def __init__(self, count: int, features: int, plan_size: int, noise: float = NOISE):
        super().__init__()
        self.noise = noise
        shapes = {"mean": (features,), "inv_scale": (features,), "x": (count, features), "chol": (count, count),
                  "alpha": (count, plan_size), "plan_mean": (plan_size,), "lengthscale": (), "c2": ()}
        for name, shape in shapes.items():
            self.register_buffer(name, torch.zeros(shape, dtype=torch.float64))

    def kernel(self, z: torch.Tensor) -> torch.Tensor:
        """k(z, x) [B, N] for standardised inputs z [B, F]."""
        return torch.exp(-torch.cdist(z, self.x).square() / (2 * self.lengthscale ** 2))

    def forward(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """μ(s) [B, P] and the plan variance c²·(v(s) + noise) [B] for features [B, F] (float64)."""
        k = self.kernel((features - self.mean) * self.inv_scale)
        w = torch.linalg.solve_triangular(self.chol, k.T, upper=False)  # L⁻¹ k*, [N, B]
        v = (1 - w.square().sum(0)).clamp(min=0)
        return self.plan_mean + k @ self.alpha, self.c2 * (v + self.noise)

    def held_out(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Each training start's leave-one-out μ [N, P] and plan variance [N]: its ball were it a new start."""
        inv_diag = torch.cholesky_inverse(self.chol).diagonal()
        fitted = self.chol @ (self.chol.T @ self.alpha)  # K·α: the training plans less their mean
        return self.plan_mean + fitted - self.alpha / inv_diag[:, None], self.c2 / inv_diag


class PlanPrior(nn.Module):
    """Per-task GP plan priors and the trust-region penalty they give a plan (zero for a task with none)."""

    def __init__(self, config: dict[str, Any]):
        super().__init__()
        self.config = config
        self.quantile = float(config.get("quantile", QUANTILE))
        noise = float(config.get("noise", NOISE))
        sizes = [*config["counts"], config["features"], config["plan_size"]]
        if not all(isinstance(n, int) and 0 <= n <= MAX_SIZE for n in sizes) or noise <= 0:
            raise ValueError(f"a plan prior needs start counts and sizes from 0 to {MAX_SIZE} and a positive nugget")
        self.tasks = nn.ModuleList(TaskPrior(int(n), int(config["features"]), int(config["plan_size"]), noise)
                                   for n in config["counts"])

    def penalty(self, task: torch.Tensor, obs0: torch.Tensor, goal: torch.Tensor,
                actions: torch.Tensor) -> torch.Tensor:
        """½·relu(d² − r₀²) per plan [B] (float32), differentiable in the actions."""
        features = start_features(obs0, goal)
        out = torch.zeros(len(task))
        for i, prior in enumerate(self.tasks):
            if prior.x.shape[0] == 0:
                continue
            out = torch.where(task == i, self.penalty_within(*prior(features), actions), out)
        return out

    def penalty_within(self, mean: torch.Tensor, variance: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
        """The penalty [B] of plans [B, H, A] in the balls of means [B, P] and plan variances [B]."""
        flat = actions.flatten(1).double()
        return (0.5 * torch.relu((flat - mean).square().sum(1) / variance - radius(flat.shape[1],
                                                                                   self.quantile))).float()

    def held_out(self, task: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """The leave-one-out balls (means [N, P], variances [N]) of the training starts of tasks `task` [N], in the
        order they were fitted; a task without a prior gets an infinite ball."""
        mean = torch.zeros(len(task), int(self.config["plan_size"]), dtype=torch.float64)
        variance = torch.full((len(task),), torch.inf, dtype=torch.float64)
        for i, prior in enumerate(self.tasks):
            rows = (task == i).nonzero().squeeze(-1)
            if prior.x.shape[0]:
                mean[rows], variance[rows] = prior.held_out()
        return mean, variance


def radius(size: int, quantile: float = QUANTILE) -> float:
    """The ball's squared radius r₀² for plans of `size` entries: the χ² mean plus `quantile` standard deviations."""
    return size + quantile * math.sqrt(2 * size)


def fit_task(starts: Starts, lengthscales: Sequence[float] = LENGTHSCALES,
             coverage: float = COVERAGE) -> dict[str, torch.Tensor]:
    """One task's GP buffers: the lengthscale with the least leave-one-out error, and c² scaled so that the ball
    holds `coverage` of the held-out a⁺ (split-conformal on the leave-one-out predictions)."""
    x = starts.features.double()
    y = starts.plans.flatten(1).double()
    mean, std = x.mean(0), x.std(0, unbiased=False)
    inv_scale = torch.where(std > 1e-6, 1 / std.clamp(min=1e-6), torch.zeros_like(std))  # constant entries: out
    z, plan_mean = (x - mean) * inv_scale, y.mean(0)
    dims = max(1, int((inv_scale > 0).sum()))
    best = None
    for scale in lengthscales:
        ell = torch.tensor(scale * math.sqrt(dims), dtype=torch.float64)
        fit = _loo(z, y - plan_mean, ell)
        if best is None or fit[0] < best[0]:
            best = fit
    _, ell, chol, alpha, c2, score = best
    n = len(score)
    rank = min(n, math.ceil((n + 1) * coverage))  # the conformal order statistic (all of them, for few starts)
    c2 = c2 * torch.sort(score).values[rank - 1] / radius(y.shape[1])
    return {"mean": mean, "inv_scale": inv_scale, "x": z, "chol": chol, "alpha": alpha, "plan_mean": plan_mean,
            "lengthscale": ell, "c2": c2}


def _loo(z: torch.Tensor, y: torch.Tensor, ell: torch.Tensor) -> tuple[float, torch.Tensor, ...]:
    """The leave-one-out squared error of a GP with lengthscale `ell`, and its buffers: the Cholesky factor, the
    weights, c² (the mean of each held-out residual's square over its predictive variance, per plan entry) and
    each held-out a⁺'s d² under that c²."""
    k = torch.exp(-torch.cdist(z, z).square() / (2 * ell ** 2)) + NOISE * torch.eye(len(z), dtype=torch.float64)
    chol = torch.linalg.cholesky(k)
    alpha = torch.cholesky_solve(y, chol)
    inv_diag = torch.cholesky_inverse(chol).diagonal()
    residual = alpha / inv_diag[:, None]  # y_i − μ_{−i}(x_i)
    var = 1 / inv_diag  # the held-out predictive variance, the nugget included
    c2 = (residual.square().mean(1) / var).mean()
    return float(residual.square().mean()), ell, chol, alpha, c2, residual.square().sum(1) / (c2 * var)


def fit(starts: Sequence[Starts | None], features: int, plan_size: int) -> PlanPrior:
    """A fitted prior over every task of a layout (None or fewer than 2 starts: no prior for that task)."""
    fitted = [fit_task(s) if s is not None and len(s.plans) >= 2 else None for s in starts]
    prior = PlanPrior({"counts": [0 if f is None else len(f["x"]) for f in fitted], "features": features,
                       "plan_size": plan_size, "quantile": QUANTILE, "noise": NOISE})
    for module, buffers in zip(prior.tasks, fitted, strict=True):
        for name, value in (buffers or {}).items():
            setattr(module, name, value.clone())
    return prior
