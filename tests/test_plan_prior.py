"""The GP plan prior: it interpolates the training a⁺, its leave-one-out fit is the explicit refit's, its penalty is
zero in the ball and grows outside it, and it travels in the checkpoint."""

from __future__ import annotations

import math

import pytest
import torch

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.models import checkpoint, plan_prior
from worldmodel_audit.models.layout import TaskLayout
from worldmodel_audit.models.rssm import RSSMLite

H, A, F = 6, 2, 5


def _starts(n: int, seed: int = 0) -> plan_prior.Starts:
    """Plans that vary smoothly with the start, as an expert's do, plus a constant feature (dropped)."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.rand(n, F, generator=gen, dtype=torch.float64)
    x[:, -1] = 0.5
    t = torch.linspace(0, 1, H, dtype=torch.float64)
    plans = torch.stack([torch.sin(3 * x[:, 0, None] + t) * x[:, 1, None], torch.cos(2 * x[:, 2, None] * t)], -1)
    return plan_prior.Starts(x, plans.clamp(-1, 1))


def _prior(*starts: plan_prior.Starts | None) -> plan_prior.PlanPrior:
    return plan_prior.fit(list(starts), F, H * A)


def test_interpolates_the_training_plans_with_no_penalty():
    s = _starts(30)
    prior = _prior(s)
    mu, var = prior.tasks[0](s.features)
    assert torch.allclose(mu.view(-1, H, A), s.plans, atol=0.05)  # the nugget smooths a little
    assert float(var.max()) < float(prior.tasks[0].c2) * 1e-2  # the ball shrinks to the data
    task = torch.zeros(30, dtype=torch.long)
    zero = prior.penalty(task, s.features[:, :-3].float(), s.features[:, -3:].float(), s.plans.float())
    assert float(zero.abs().max()) == 0.0


def test_penalty_grows_outside_the_ball_and_pulls_toward_the_prior_mean():
    s = _starts(30)
    prior = _prior(s)
    task, obs0, goal = torch.zeros(1, dtype=torch.long), s.features[:1, :-3].float(), s.features[:1, -3:].float()
    near, far = s.plans[:1].float() + 0.01, s.plans[:1].float() + 0.3
    assert float(prior.penalty(task, obs0, goal, far)) > 1e3 * max(float(prior.penalty(task, obs0, goal, near)), 1)
    far.requires_grad_(True)
    (grad,) = torch.autograd.grad(prior.penalty(task, obs0, goal, far).sum(), far)
    assert torch.isfinite(grad).all() and (grad > 0).all()  # descending the penalty moves the plan back to a⁺


def test_leave_one_out_matches_refitting_without_the_start():
    s = _starts(12, seed=3)
    z = (s.features - s.features.mean(0))[:, :-1] / s.features.std(0, unbiased=False)[:-1]
    y = s.plans.flatten(1) - s.plans.flatten(1).mean(0)
    ell = torch.tensor(0.7, dtype=torch.float64)
    error, *_ = plan_prior._loo(z, y, ell)

    def kernel(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.exp(-torch.cdist(a, b).square() / (2 * ell ** 2))
    residuals = []
    for i in range(len(z)):
        rest = torch.arange(len(z)) != i
        k = kernel(z[rest], z[rest]) + plan_prior.NOISE * torch.eye(int(rest.sum()), dtype=torch.float64)
        mu = kernel(z[i:i + 1], z[rest]) @ torch.linalg.solve(k, y[rest])
        residuals.append(y[i] - mu[0])
    assert error == pytest.approx(float(torch.stack(residuals).square().mean()), rel=1e-6)


def test_a_task_without_starts_has_no_penalty():
    s = _starts(10)
    prior = _prior(None, s)
    task = torch.tensor([0, 1])
    obs0, goal = s.features[:2, :-3].float(), s.features[:2, -3:].float()
    out = prior.penalty(task, obs0, goal, torch.ones(2, H, A))
    assert float(out[0]) == 0.0 and float(out[1]) > 0


def test_travels_in_the_checkpoint(tmp_path):
    layout = TaskLayout(("PickCube-v1",), (F - 3,), (("grasped",),), goal_dim=3, action_dim=A, horizon=H)
    model = RSSMLite({"layout": layout.to_json(), "hidden": 16, "latent": 4})
    s = _starts(10)
    model.attach_plan_prior(_prior(s))
    path = checkpoint.save(tmp_path / "m.safetensors", "rssm-lite", model.config, model.state_dict())
    loaded = checkpoint.load(path)
    args = (torch.zeros(10, dtype=torch.long), s.features[:, :-3].float(), s.features[:, -3:].float(),
            s.plans.float() + 0.5)
    model.eval()
    assert torch.equal(loaded.success_logit(*args), model.success_logit(*args))
    assert torch.all(model.success_logit(*args) < model.head_logit(*args))  # far plans lose score
    assert not math.isclose(float(loaded.plan_prior.tasks[0].c2), 0.0)


def test_the_held_out_balls_are_those_of_a_gp_fitted_without_the_start():
    s = _starts(12, seed=5)
    prior = _prior(s)
    part = prior.tasks[0]
    mean, variance = prior.held_out(torch.zeros(12, dtype=torch.long))

    def kernel(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        return torch.exp(-torch.cdist(a, b).square() / (2 * part.lengthscale ** 2))
    for i in (0, 7):
        rest = torch.arange(12) != i
        x, y = part.x[rest], s.plans.flatten(1)[rest] - part.plan_mean
        k = kernel(x, x) + plan_prior.NOISE * torch.eye(11, dtype=torch.float64)
        ks = kernel(part.x[i:i + 1], x)
        mu = part.plan_mean + ks @ torch.linalg.solve(k, y)
        var = part.c2 * (1 + plan_prior.NOISE - ks @ torch.linalg.solve(k, ks.T))
        assert torch.allclose(mean[i], mu[0], atol=1e-6) and float(variance[i]) == pytest.approx(float(var))


@pytest.mark.parametrize("count", [12, 60])
def test_each_ball_holds_the_coverage_share_of_the_held_out_plans(count: int):
    s = _starts(count, seed=count)
    prior = _prior(s)
    task = torch.zeros(count, dtype=torch.long)
    outside = prior.penalty_within(*prior.held_out(task), s.plans) > 1e-6  # the edge one: rounding
    rank = min(count, math.ceil((count + 1) * plan_prior.COVERAGE))
    assert int(outside.sum()) == count - rank  # the conformal order statistic sits on the ball's edge


def test_a_checkpoint_declaring_a_huge_prior_is_refused_before_allocating(tmp_path):
    layout = TaskLayout(("PickCube-v1",), (F - 3,), (("grasped",),), goal_dim=3, action_dim=A, horizon=H)
    model = RSSMLite({"layout": layout.to_json(), "hidden": 16, "latent": 4})
    path = checkpoint.save(tmp_path / "m.safetensors", "rssm-lite",
                           {**model.config, "plan_prior": {"counts": [10 ** 9], "features": F, "plan_size": H * A}},
                           model.state_dict())
    with pytest.raises(AuditError, match="plan prior needs start counts"):
        checkpoint.load(path)
