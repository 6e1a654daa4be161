"""Model specs, safe checkpoint loading, batching, output validation and the score cache."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import torch

from worldmodel_audit.core.defaults import REPEAT_CHECK_BATCHES
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.models import checkpoint
from worldmodel_audit.models.protocol import Batch
from worldmodel_audit.models.scoring import batches, score_audit_set, score_branches
from worldmodel_audit.models.spec import load_here, load_model

TOYS = Path(__file__).with_name("toy_models.py")
DIMS = {"PickCube-v1": 42, "StackCube-v1": 48, "PushCube-v1": 35}


@pytest.fixture(scope="module")
def ref() -> fmt.AuditSet:
    return fmt.load(fmt.REFERENCE_SET)


def mlp_config() -> dict:
    return {"hidden": 16, "tasks": {t: {"obs_dim": d, "goal_dim": 3, "horizon": 50, "action_dim": 4}
                                    for t, d in DIMS.items()}}


def test_file_factory_spec() -> None:
    model = load_model(f"{TOYS}:constant")
    assert model.content_hash == "toy-constant-0.5"
    assert model.model.score(Batch("PickCube-v1", np.zeros(2, np.int64), np.zeros((2, 42), np.float32),
                                   np.zeros((2, 3), np.float32), np.zeros((2, 50, 4), np.float32))).shape == (2,)


def test_module_factory_spec() -> None:
    assert load_model("toy_models:action_blind").content_hash == "toy-action-blind"  # tests/ is on sys.path
    with pytest.raises(AuditError, match="cannot import 'no_such_module'"):
        load_model("no_such_module:factory")
    with pytest.raises(AuditError, match="has no callable 'nope'"):
        load_model(f"{TOYS}:nope")


@pytest.mark.parametrize("spec", ["missing.safetensors", "missing.pt", "no-colon-here", "reference:nope"])
def test_bad_specs_are_clear_errors(spec: str) -> None:
    with pytest.raises(AuditError):
        load_model(spec)


def test_safetensors_round_trip(tmp_path: Path, ref: fmt.AuditSet) -> None:
    from worldmodel_audit.models.mlp import MLPScorer

    torch.manual_seed(0)
    net = MLPScorer(mlp_config())
    path = checkpoint.save(tmp_path / "m.safetensors", "mlp", mlp_config(), net.state_dict())
    loaded = load_model(str(path))
    branches = ref.branches[:40]
    np.testing.assert_allclose(score_branches(loaded, branches), score_branches(
        type(loaded)(net, "in-memory", "x"), branches))
    assert set(loaded.tasks) == set(DIMS)


def test_pt_with_plain_tensors_is_accepted(tmp_path: Path) -> None:
    from worldmodel_audit.models.mlp import MLPScorer

    net = MLPScorer(mlp_config())
    torch.save({"format": 1, "architecture": "mlp", "config": mlp_config(), "state_dict": net.state_dict()},
               tmp_path / "m.pt")
    assert set(load_model(str(tmp_path / "m.pt")).tasks) == set(DIMS)


class _Evil:
    def __reduce__(self):
        return (os.system, (f"touch {os.environ['EVIL_MARKER']}",))


def test_pickle_that_would_run_code_is_refused_without_running(tmp_path: Path, monkeypatch) -> None:
    marker = tmp_path / "pwned"
    monkeypatch.setenv("EVIL_MARKER", str(marker))
    torch.save({"format": 1, "architecture": "mlp", "config": {}, "state_dict": {"w": _Evil()}}, tmp_path / "e.pt")
    with pytest.raises(AuditError, match=r"refused.*posix\.system|refused.*os\.system"):
        load_model(str(tmp_path / "e.pt"))
    assert not marker.exists()


def test_corrupted_and_foreign_checkpoints(tmp_path: Path) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"\x00" * 64)
    with pytest.raises(AuditError, match="not a valid safetensors file"):
        load_model(str(bad))
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(tmp_path / "plain.safetensors"))
    with pytest.raises(AuditError, match="no 'worldmodel_audit' config"):
        load_model(str(tmp_path / "plain.safetensors"))
    checkpoint.save(tmp_path / "arch.safetensors", "transformer-xl", {}, {"w": torch.zeros(2)})
    with pytest.raises(AuditError, match="unknown architecture 'transformer-xl'"):
        load_model(str(tmp_path / "arch.safetensors"))
    checkpoint.save(tmp_path / "shape.safetensors", "mlp", mlp_config(), {"w": torch.zeros(2)})
    with pytest.raises(AuditError, match="weights do not fit"):
        load_model(str(tmp_path / "shape.safetensors"))
    (tmp_path / "legacy.pt").write_bytes(b"not a zip")
    with pytest.raises(AuditError, match="not a torch zip checkpoint"):
        load_model(str(tmp_path / "legacy.pt"))


def test_batches_never_mix_tasks(ref: fmt.AuditSet) -> None:
    seen = 0
    for idx, batch in batches(ref.branches, batch_size=100):
        assert {ref.branches[i].env_id for i in idx} == {batch.env_id}
        assert batch.actions.shape == (len(idx), 50, 4) and batch.obs0.dtype == np.float32
        seen += len(idx)
    assert seen == len(ref.branches)


@pytest.mark.parametrize("factory", ["wrong_shape", "nan_some"])
def test_malformed_outputs_become_nan(factory: str, ref: fmt.AuditSet) -> None:
    scores = score_branches(load_model(f"{TOYS}:{factory}"), ref.branches[:300])
    assert np.isnan(scores).any()


def test_unsupported_task_is_a_clear_error(ref: fmt.AuditSet) -> None:
    with pytest.raises(AuditError, match="supports PickCube-v1; cannot audit it on PushCube-v1, StackCube-v1"):
        score_branches(load_model(f"{TOYS}:pick_only"), ref.branches)


def test_score_cache_scores_once(tmp_path: Path, ref: fmt.AuditSet) -> None:
    import toy_models

    model = load_here(f"{TOYS}:counting")  # in this process, so that its count is seen here
    toy_models.Counting.scored = 0
    type(model.model).scored = 0
    a = score_audit_set(model, ref, cache_dir=tmp_path)
    first = type(model.model).scored
    b = score_audit_set(model, ref, cache_dir=tmp_path)
    assert len(list(batches(ref.branches))) <= REPEAT_CHECK_BATCHES  # so every batch is scored again, once, to see
    assert first == 2 * len(ref.branches) and type(model.model).scored == first  # that the model repeats itself
    np.testing.assert_array_equal(a, b)


def test_a_model_in_its_scoring_child_scores_as_it_does_in_this_process(tmp_path: Path, ref: fmt.AuditSet) -> None:
    """A factory spec runs in a scoring child; its scores, gradients and declarations are those of the same model
    loaded here, and the child is gone once the model is."""
    from worldmodel_audit.models.isolated import IsolatedModel
    from worldmodel_audit.models.scoring import gradient_candidates

    path = tmp_path / "factory.py"
    path.write_text("from worldmodel_audit.models import checkpoint\n\n\ndef make():\n    return checkpoint.load("
                    "checkpoint.reference_checkpoint('rssm-lite-pairwise-rank'))\n")
    spec = f"{path}:make"
    child, here = load_model(spec, tasks="PushCube-v1,PickCube-v1"), load_here(spec, tasks="PushCube-v1,PickCube-v1")
    assert isinstance(child.model, IsolatedModel) and not isinstance(here.model, IsolatedModel)
    assert (child.tasks, child.control_mode, child.content_hash) == (here.tasks, here.control_mode, here.content_hash)
    push = [b for b in ref.branches if b.env_id == "PushCube-v1"][:40]
    np.testing.assert_array_equal(score_branches(child, push), score_branches(here, push))
    b = push[0]
    plans = np.stack([b.actions, b.actions * 0.5])
    for got, want in zip(gradient_candidates(child, b.env_id, b.seed, b.obs[0], b.goal, plans),
                         gradient_candidates(here, b.env_id, b.seed, b.obs[0], b.goal, plans), strict=True):
        np.testing.assert_array_equal(got, want)
    proc = child.model._child._proc
    del child
    import gc

    gc.collect()
    assert proc.poll() is not None  # the child ended with its model
