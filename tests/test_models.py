"""Reference models: regimes and their loss terms, determinism, and the checkpoint round trip."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from worldmodel_audit.core.defaults import REGIMES
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models import losses
from worldmodel_audit.models import train as tr
from worldmodel_audit.models.scoring import score_branches
from worldmodel_audit.models.spec import load_model

TINY = {"steps": 3, "hidden": 16, "latent": 4, "batch_size": 8}


@pytest.fixture(scope="module")
def ref() -> fmt.AuditSet:
    return fmt.load(fmt.REFERENCE_SET, verify=False)


def test_regimes_see_cumulative_training_data(ref: fmt.AuditSet) -> None:
    roles = {r: {b.role for b in tr.regime_branches(ref, r)} for r in REGIMES}
    assert roles["success-only"] == {"positive"}
    assert roles["random-fail"] == {"positive", "random_failure"}
    assert roles["action-interv"] == roles["pairwise-rank"] == {"positive", "random_failure", "negative"}
    assert all(b.split == "train" for r in REGIMES for b in tr.regime_branches(ref, r))
    held = tr.regime_branches(ref, "pairwise-rank", ("open-lift", "no-release-stack"))
    assert held and not {b.operator for b in held} & {"open-lift", "no-release-stack"}


@pytest.mark.parametrize("model", tr.MODELS)
@pytest.mark.parametrize("regime", REGIMES)
def test_loss_terms_per_regime(ref: fmt.AuditSet, model: str, regime: str) -> None:
    cfg = tr.TrainConfig(model=model, regime=regime, **TINY)
    branches = tr.regime_branches(ref, regime)[:40]
    layout = tr.layout_of(ref)
    data = tr.tensors(branches, layout)
    net = tr.all_architectures()[model]({"layout": layout.to_json(), "hidden": 16, "latent": 4})
    pairs = tr.pair_indices(branches)
    pair_batch = (tr._take(data, pairs[:, 0]), tr._take(data, pairs[:, 1])) if regime == "pairwise-rank" else None
    terms = tr.loss_terms(net, cfg, data, pair_batch)
    assert set(terms) == ({"dyn", "cls", "pair"} if regime == "pairwise-rank" else {"dyn", "cls"})
    assert all(torch.isfinite(v) and v >= 0 for v in terms.values())
    sum(terms.values()).backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in net.parameters())


def test_pair_margin_and_masked_losses() -> None:
    z_pos, z_neg = torch.tensor([2.0, 0.0]), torch.tensor([0.5, 0.5])
    assert losses.pair_margin(z_pos, z_neg, margin=1.0).item() == pytest.approx((0.0 + 1.5) / 2)
    pred, target = torch.ones(2, 3, 4), torch.zeros(2, 3, 4)
    mask = torch.tensor([[1.0, 1.0, 0.0, 0.0], [1.0, 0.0, 0.0, 0.0]])
    assert losses.masked_mse(pred, target, mask).item() == pytest.approx(1.0)


@pytest.mark.parametrize("model", tr.MODELS)
def test_training_is_deterministic_for_a_seed(ref: fmt.AuditSet, model: str) -> None:
    a = tr.train(ref, tr.TrainConfig(model=model, regime="pairwise-rank", seed=3, **TINY), progress=False)
    b = tr.train(ref, tr.TrainConfig(model=model, regime="pairwise-rank", seed=3, **TINY), progress=False)
    c = tr.train(ref, tr.TrainConfig(model=model, regime="pairwise-rank", seed=4, **TINY), progress=False)
    sa, sb, sc = (r.model.state_dict() for r in (a, b, c))
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


@pytest.mark.parametrize("model", tr.MODELS)
def test_checkpoint_round_trip_through_the_safe_loader(ref: fmt.AuditSet, model: str, tmp_path: Path) -> None:
    result = tr.train(ref, tr.TrainConfig(model=model, regime="success-only", **TINY), progress=False)
    path = tr.save(result, tmp_path / f"{model}.safetensors")
    loaded = load_model(str(path))
    branches = ref.branches[::40]
    from worldmodel_audit.models.protocol import LoadedModel

    direct = score_branches(LoadedModel(result.model, "direct", "x"), branches)
    np.testing.assert_array_equal(score_branches(loaded, branches), direct)
    assert np.all((direct >= 0) & (direct <= 1))
    assert set(loaded.tasks) == {"PickCube-v1", "StackCube-v1", "PushCube-v1"}
    assert tr.rollout_mse(loaded.model, ref) >= 0.0


def test_balanced_kl_is_clipped_at_free_bits_and_matches_the_closed_form() -> None:
    from torch.distributions import Normal

    mean, std = torch.zeros(4, 5, 3), torch.ones(4, 5, 3)
    assert losses.balanced_kl(Normal(mean, std), Normal(mean, std), free_nats=1.0).item() == pytest.approx(1.0)
    q, p = Normal(mean + 2.0, std), Normal(mean, std * 0.5)
    per_latent = np.log(0.5 / 1.0) + (1.0 + 4.0) / (2 * 0.25) - 0.5
    assert losses.balanced_kl(q, p, free_nats=0.0).item() == pytest.approx(3 * per_latent, rel=1e-5)


def test_filtered_rows_do_not_change_the_open_loop_rows(ref: fmt.AuditSet) -> None:
    layout = tr.layout_of(ref)
    data = tr.tensors(ref.branches[:12], layout)
    net = tr.all_architectures()["rssm-lite"]({"layout": layout.to_json(), "hidden": 16, "latent": 4})
    with torch.no_grad():
        alone = net(data.task, data.obs[:, 0], data.goal, data.actions)
        filtered = torch.arange(12) >= 8
        mixed = net.rollout(data.task, data.obs[:, 0], data.goal, data.actions, obs=data.obs, filtered=filtered)
    torch.testing.assert_close(mixed["success_logit"][:8], alone["success_logit"][:8])
    torch.testing.assert_close(mixed["obs_pred"][:8], alone["obs_pred"][:8])
    assert mixed["posteriors"].mean.shape == (4, layout.horizon, 4)
    assert not torch.allclose(mixed["obs_pred"][8:], alone["obs_pred"][8:])


@pytest.mark.parametrize("name", ["rssm-lite-pairwise-rank", "rssm-lite-success-only"])
def test_the_scoring_path_gives_the_forward_success_logit_bit_for_bit(ref: fmt.AuditSet, name: str) -> None:
    from worldmodel_audit.models.scoring import candidate_batch

    model = load_model(f"reference:{name}").model
    unit = ref.select(split="test")[0]
    actions = np.stack([unit.positive.actions, *(b.actions for b in unit.negatives)])
    batch = candidate_batch(unit.env_id, unit.seed, unit.positive.obs[0], unit.positive.goal, actions)
    with torch.no_grad():
        full = model(*model.batch_tensors(batch))["success_logit"]
    assert torch.equal(model.success_logit(*model.batch_tensors(batch)).detach(), full)
    scores, grad = model.score_and_grad(batch)
    np.testing.assert_array_equal(scores, model.score(batch))
    assert grad.shape == actions.shape and np.isfinite(grad).all() and np.abs(grad).sum() > 0
