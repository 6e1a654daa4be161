"""Training starts at scale on real ManiSkill: `wmaudit starts` admits the expert's a⁺ from fresh seeds by replay,
never a val/test seed or start, resumes to the same set, and `wmaudit train --mined` learns its plan prior from them."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import requires_sim, wmaudit

from worldmodel_audit.core.defaults import CONSERVATIVE_REGIME, STARTS_FIRST_SEED
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.engine import labeling
from worldmodel_audit.models import train as tr
from worldmodel_audit.models.spec import ModelSpec

pytestmark = [requires_sim, pytest.mark.sim]
PUSH = "PushCube-v1"


@pytest.fixture(scope="module")
def starts(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("starts") / "push"
    res = wmaudit("starts", "--tasks", PUSH, "--per-task", "3", "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    assert "3 training starts" in res.stdout
    return out


def test_the_starts_are_replayed_expert_plans_from_fresh_seeds(starts: Path) -> None:
    aset = fmt.load(starts)
    assert [b.role for b in aset.branches] == ["positive"] * 3 and all(b.success for b in aset.branches)
    assert {b.split for b in aset.branches} == {fmt.MINED_SPLIT} and not labeling.label_branches(aset)
    assert min(b.seed for b in aset.branches) >= STARTS_FIRST_SEED
    assert aset.manifest["mining"]["model"] is None and aset.manifest["mining"]["planners"] == []
    from worldmodel_audit.sim.replay import replay_for

    replay = replay_for(aset)
    for b in aset.branches:  # each a⁺ succeeds again from its seed, at its recorded start
        rollout = replay(b.env_id, b.seed, b.actions)
        assert rollout.succeeded and rollout.init_state_sha256 == b.init_state_sha256


def test_starts_skip_the_val_and_test_seeds_and_a_rerun_gives_the_same_set(starts: Path, tmp_path: Path) -> None:
    ref = fmt.load(fmt.REFERENCE_SET)
    held = sorted(u.seed for u in ref.select(task=PUSH) if u.split in ("val", "test"))
    out = tmp_path / "near"
    res = wmaudit("starts", "--tasks", PUSH, "--per-task", "2", "--first-seed", str(held[0]), "--out", str(out))
    assert res.returncode == 0, res.stderr[-2000:]
    near = fmt.load(out)
    seeds = {b.seed for b in near.branches}
    assert len(seeds) == 2 and not seeds & set(held)
    assert re.search(r"; [1-9]\d* held-out seed\(s\) skipped", res.stdout), res.stdout
    assert not {b.init_state_sha256 for b in near.branches} & {
        u.positive.init_state_sha256 for u in ref.units.values() if u.split in ("val", "test")}
    again = wmaudit("starts", "--tasks", PUSH, "--per-task", "3", "--out", str(tmp_path / "again"))
    assert again.returncode == 0, again.stderr[-2000:]
    assert fmt.load(tmp_path / "again").content_hash == fmt.load(starts).content_hash  # the same run, the same set


def test_a_run_needs_a_model_exactly_when_it_has_planners(tmp_path: Path) -> None:
    bases_only = labeling.MineConfig((PUSH,), (), (), bases_per_task=1)
    with pytest.raises(AuditError, match="takes no model"):
        labeling.Miner(ModelSpec("reference:rssm-lite-pairwise-rank"), bases_only, tmp_path / "a").run()
    with pytest.raises(AuditError, match="needs a model"):
        labeling.Miner(None, labeling.MineConfig((PUSH,), ("cem",)), tmp_path / "b").run()
    with pytest.raises(AuditError, match="one start"):
        labeling.MineConfig((PUSH,), ("cem",), ())


def test_the_conservative_regime_fits_its_plan_prior_on_the_starts_too(starts: Path) -> None:
    ref, extra = fmt.load(fmt.REFERENCE_SET, verify=False), fmt.load(starts)
    cfg = tr.TrainConfig(model="rssm-lite", regime=CONSERVATIVE_REGIME, steps=2, max_steps=2, hidden=16, latent=4,
                         batch_size=8, cons_batch=2, check_starts=2, check_budget=20, sim_check=False,
                         target_exploit=1.0)
    model = tr.train(ref, cfg, progress=False, mined=[extra]).model
    layout = model.adapter.layout
    own = sum(b.env_id == PUSH and b.split == "train" and b.role == "positive" for b in ref.branches)
    assert model.plan_prior.tasks[layout.task_index(PUSH)].x.shape[0] == own + 3
    t = tr.tensors(extra.branches, layout)
    assert float(model.plan_prior.penalty(t.task, t.obs[:, 0], t.goal, t.actions).max()) == 0.0
    assert np.all(model.plan_prior.penalty(t.task, t.obs[:, 0], t.goal, torch.zeros_like(t.actions)).numpy() > 0)
