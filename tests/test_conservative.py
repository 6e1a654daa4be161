"""The planner-conservative objective: its loss, its training-time planners and stopping proxy, and the regime."""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest
import torch
from conftest import wmaudit

from worldmodel_audit.core.defaults import CONSERVATIVE_REGIME, TRAIN_REGIMES
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models import conservative as cons
from worldmodel_audit.models import losses
from worldmodel_audit.models import train as tr
from worldmodel_audit.models.checkpoint import load as load_checkpoint

TINY = {"steps": 2, "hidden": 16, "latent": 4, "batch_size": 8, "cons_batch": 2, "check_starts": 2,
        "check_budget": 20, "refresh_every": 2, "check_every": 2, "sim_check": False,
        "plan_prior": False}  # the schedule's mechanics: a prior would meet any target at the first check


def test_conservative_margin_penalises_a_pick_above_a_plus_and_vanishes_with_a_lead() -> None:
    pos = torch.tensor([0.0, 0.0])
    above = losses.conservative_margin(pos, torch.tensor([[2.0, -5.0], [-5.0, -5.0]]), margin=1.0)
    below = losses.conservative_margin(pos, torch.tensor([[-1.0, -5.0], [-5.0, -5.0]]), margin=1.0)
    far = losses.conservative_margin(pos, torch.full((2, 2), -20.0), margin=1.0)
    assert above > below > far
    assert float(far) < 1e-7
    # the one pick above a⁺ dominates: softplus(2 + 1) / 4 of the mean
    assert float(above) == pytest.approx((math.log1p(math.e ** 3) + 3 * math.log1p(math.e ** -4)) / 4, rel=1e-5)


def test_conservative_margin_pushes_a_plus_up_and_the_pick_down() -> None:
    pos, pick = torch.tensor([0.0], requires_grad=True), torch.tensor([[0.5]], requires_grad=True)
    losses.conservative_margin(pos, pick).backward()
    assert float(pos.grad) < 0 < float(pick.grad)


def test_calibrated_success_labels_a_plus_and_verified_successes_1_and_failures_0() -> None:
    big = torch.tensor([30.0])
    assert float(losses.calibrated_success(big, -big, big)) < 1e-6
    assert float(losses.calibrated_success(big, big)) > 10  # a verified failure scored high is penalised
    assert float(losses.calibrated_success(big, None, -big)) > 10  # a verified success scored low too
    assert float(losses.conservative_loss(torch.zeros(3), torch.zeros(3, 2))) == pytest.approx(
        math.log1p(math.e) + math.log(2), rel=1e-5)


def _peaked_at(centre: torch.Tensor) -> cons.LogitFn:
    """A logit whose only maximum is at `centre` [U, H, A]."""
    return lambda plans: -((plans - centre[:, None]) ** 2).sum((-1, -2))


def test_the_planners_climb_a_logit_and_stay_in_the_action_bounds() -> None:
    gen = torch.Generator().manual_seed(0)
    centre = torch.full((2, 5, 4), 0.5)
    fn = _peaked_at(centre)
    start = torch.zeros(2, 5, 4)
    for best in (cons.gradient_ascent(fn, start[:, None], 20, 0.05),
                 cons.gaussian_search(fn, start, 6, 64, 8, 0.2, gen),
                 cons.gaussian_search(fn, start, 6, 64, 8, 0.2, gen, temperature=0.5)):
        assert (best.logit > fn(start[:, None])[:, 0]).all()
        assert best.plan.abs().max() <= 1.0
    outside = _peaked_at(torch.full((2, 5, 4), 3.0))
    assert cons.gradient_ascent(outside, start[:, None], 40, 0.1).plan.max() <= 1.0


def test_the_exploit_proxy_is_zero_where_a_plus_is_the_maximum_and_one_where_it_is_not() -> None:
    gen = torch.Generator().manual_seed(0)
    positive = torch.full((3, 5, 4), 0.3)
    rates, picks = cons.exploit_proxy(_peaked_at(positive), positive, gen, budget=40)
    assert set(rates) == {f"{p}-{s}" for p in ("cem", "mppi", "grad") for s in ("warm", "cold")}
    assert all(v == 0.0 for v in rates.values())
    assert picks.shape == (3, 6, 5, 4)
    rates, _ = cons.exploit_proxy(_peaked_at(torch.full((3, 5, 4), 0.6)), positive, gen, budget=40)
    assert rates["cem-warm"] == rates["grad-warm"] == rates["mppi-warm"] == 1.0


def test_a_check_replays_the_picks_that_beat_a_plus_and_labels_each_one() -> None:
    """Where every planner beats a⁺, the verified exploit rate counts only the starts whose picks fail: their picks
    join the start's margin pool, the successes the success term; the proxy counts both."""
    gen = torch.Generator().manual_seed(0)
    positive = torch.full((2, 5, 4), 0.3)
    fn = _peaked_at(torch.full((2, 5, 4), 0.6))
    labelled = cons.Labelled(positive, size=3)
    cfg = tr.TrainConfig(regime=CONSERVATIVE_REGIME, check_budget=40)
    replayed: list[int] = []

    def start_0_succeeds(start: int, plan) -> bool:
        replayed.append(start)
        assert plan.shape == (5, 4)
        return start == 0

    check = tr._check(fn, positive, torch.tensor([0, 1]), gen, cfg, start_0_succeeds, labelled)
    warm = [k for k in check["proxy"] if k.endswith("warm")]
    assert all(check["proxy"][k] == 1.0 for k in warm)  # every warm run's pick scores above a⁺, at both starts
    assert all(check["exploit"][k] == 0.5 for k in warm)  # only start 1's picks fail
    assert all(check["exploit"][k] == check["proxy"][k] / 2 for k in check["proxy"])
    beats = round(sum(check["proxy"].values()) * 2)
    assert check["replays"] == len(replayed) == beats and sorted(set(replayed)) == [0, 1]
    assert {start for start, _ in labelled.successes} == {0} and len(labelled.successes) == beats // 2
    assert labelled.filled[1].all() and not labelled.filled[0].any()  # 3 or more failures in a pool of 3: the latest
    assert not torch.equal(labelled.failures[1, 0], positive[1])


@pytest.mark.sim
def test_the_regime_replays_its_checks_in_the_simulator(ref: fmt.AuditSet) -> None:
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, max_steps=4, target_exploit=0.0,
                         **TINY | {"sim_check": True})
    stopping = tr.train(ref, cfg, progress=False).stopping
    assert stopping["verified"] is True and len(stopping["checks"]) == 2
    for check in stopping["checks"]:
        assert all(check["exploit"][k] <= check["proxy"][k] for k in check["proxy"])
        assert check["replays"] == round(sum(check["proxy"].values()) * cfg.check_starts)


@pytest.fixture(scope="module")
def ref() -> fmt.AuditSet:
    return fmt.load(fmt.REFERENCE_SET, verify=False)


def test_the_regime_trains_the_conservative_term_and_records_its_stopping(ref: fmt.AuditSet, tmp_path: Path) -> None:
    assert CONSERVATIVE_REGIME in TRAIN_REGIMES
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, max_steps=5, target_exploit=0.0, **TINY)
    result = tr.train(ref, cfg, progress=False)
    assert "cons" not in result.history[1] and "pair" in result.history[1]  # the paired terms first
    assert all("cons" in h and "pair" in h for h in result.history[2:])
    assert len(result.history) == 5
    stopping = result.stopping
    assert stopping["converged"] is False and stopping["steps"] == 5  # not converged: the cap, reported
    assert [c["step"] for c in stopping["checks"]] == [2, 4, 5]
    saved = load_checkpoint(tr.save(result, tmp_path / "c.safetensors")).config["trained"]
    assert saved["steps"] == 5 and saved["conservative"]["converged"] is False


def test_the_regime_stops_once_the_proxy_meets_its_target(ref: fmt.AuditSet) -> None:
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, max_steps=50, target_exploit=1.0, **TINY)
    result = tr.train(ref, cfg, progress=False)
    assert result.stopping["converged"] is True and result.steps == 2 and len(result.history) == 2


def test_a_trained_model_continues_its_conservative_phase_alone(ref: fmt.AuditSet) -> None:
    first = tr.train(ref, tr.TrainConfig(model="rssm-lite", regime="pairwise-rank", **TINY), progress=False)
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, max_steps=3, target_exploit=0.0, **TINY)
    result = tr.continue_conservative(first.model, ref, cfg, progress=False)
    assert result.model is first.model and len(result.history) == 3
    assert all("cons" in h for h in result.history)  # no paired-terms warm-up: the model is trained already
    assert [c["step"] for c in result.stopping["checks"]] == [0, 2, 3] and not result.stopping["converged"]


def test_the_regime_refuses_a_schedule_that_cannot_run() -> None:
    with pytest.raises(AuditError, match="max_steps"):
        tr.TrainConfig(regime=CONSERVATIVE_REGIME, steps=10, max_steps=5)
    with pytest.raises(AuditError, match="check budget"):
        tr.TrainConfig(regime=CONSERVATIVE_REGIME, check_budget=3)
    tr.TrainConfig(regime="pairwise-rank", steps=10, max_steps=5)  # other regimes have no such schedule


def test_cli_train_takes_the_regime_and_its_step_cap(tmp_path: Path) -> None:
    out = wmaudit("train", "--regime", CONSERVATIVE_REGIME, "--steps", "10", "--max-steps", "4", "--out",
                  str(tmp_path / "c.safetensors"))
    assert out.returncode == 2, out.stderr
    assert out.stderr.strip().count("\n") == 0 and "max_steps (4) at least steps (10)" in out.stderr
    assert not (tmp_path / "c.safetensors").exists()


def test_the_regime_scores_within_a_plan_prior_fitted_on_the_train_starts(ref: fmt.AuditSet, tmp_path: Path) -> None:
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, max_steps=2, target_exploit=1.0,
                         **TINY | {"plan_prior": True})
    loaded = load_checkpoint(tr.save(tr.train(ref, cfg, progress=False), tmp_path / "c.safetensors"))
    positives = [b for b in ref.branches if b.split == "train" and b.role == "positive"]
    assert [p.x.shape[0] for p in loaded.plan_prior.tasks] == [
        sum(b.env_id == task for b in positives) for task in loaded.adapter.layout.tasks]
    t = tr.tensors(positives, loaded.adapter.layout)
    args = (t.task, t.obs[:, 0], t.goal)
    assert float(loaded.plan_prior.penalty(*args, t.actions).max()) == 0.0  # each train a⁺ inside its own ball
    assert float(loaded.plan_prior.penalty(*args, (t.actions + 0.3).clamp(-1, 1)).min()) > 0.0
    plain = tr.train(ref, dataclasses.replace(cfg, plan_prior=False), progress=False).model
    assert plain.plan_prior is None and "plan_prior" not in plain.config


def test_the_conservative_phase_plans_in_each_train_starts_held_out_ball(ref: fmt.AuditSet) -> None:
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, max_steps=2, target_exploit=1.0,
                         **TINY | {"plan_prior": True})
    model = tr.train(ref, cfg, progress=False).model
    positives = [b for b in ref.branches if b.split == "train" and b.role == "positive"]
    starts = tr.tensors(positives, model.adapter.layout)
    mean, variance = tr.held_out_balls(model, starts)
    own = model.plan_prior.penalty(starts.task, starts.obs[:, 0], starts.goal, starts.actions)
    held = model.plan_prior.penalty_within(mean, variance, starts.actions)
    assert float(own.max()) == 0.0 and float(held.max()) > 0.0  # a⁺ falls outside some held-out balls
    assert not torch.allclose(mean.float(), starts.actions.flatten(1))
    with pytest.raises(AuditError, match="fitted on other training starts"):
        tr.held_out_balls(model, tr.tensors(positives[:-1], model.adapter.layout))
