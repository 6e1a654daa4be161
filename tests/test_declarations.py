"""Declaring a model's score kind and tasks without re-saving it; `--world-model-class` from the working
directory; the notebook API (`wma.audit`, `wma.attack`, `wma.score`, `wma.train_arrays`) on live objects."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, requires_sim, session_env, stamped

import worldmodel_audit as wma
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.models.spec import load_model

HERE = Path(__file__).resolve().parent / "user_models"
sys.path.insert(0, str(HERE))
from tiny_wm import TinyWorldModel  # noqa: E402

# subprocesses run this checkout, whatever their working directory (the venv's editable install may be another's)
ENV = {**os.environ, "PYTHONPATH": f"{REPO / 'src'}{os.pathsep}{REPO}", "PYTHONWARNINGS": "ignore"}

NEGATIVE_DISTANCE = '''
import numpy as np

class NegativeDistance:
    """A planner objective: minus the distance of the commanded end-effector travel to the goal (never > 0)."""
    content_hash = "negative-distance-v1"

    def score(self, batch):
        travel = 0.04 * batch.actions[:, :, :3].sum(axis=1)
        return -np.linalg.norm(batch.goal - (batch.obs0[:, 18:21] + travel), axis=1)

def make():
    return NegativeDistance()
'''


class TaskIndexed(torch.nn.Module):
    """A model file that takes task_index and was saved without a record of its tasks."""

    def forward(self, obs0: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor,
                task_index: torch.Tensor) -> torch.Tensor:
        return torch.sigmoid(actions.mean(dim=(1, 2)) + task_index.float())


def _negative_distance(folder: Path) -> str:
    (folder / "negdist.py").write_text(NEGATIVE_DISTANCE)
    return f"{folder / 'negdist.py'}:make"


def _wmaudit(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", *args], capture_output=True, text=True,
                          env=session_env(ENV), cwd=cwd)


def test_a_negative_distance_model_gets_a_hint_and_a_flag_declares_it(tmp_path: Path) -> None:
    spec = _negative_distance(tmp_path)
    plain = _wmaudit("audit", "--world-model", spec, "--tasks", "PushCube-v1", "--no-cache")
    assert plain.returncode == 1, plain.stderr
    assert "FAIL: unsafe scores" in plain.stdout, plain.stdout
    hints = [line for line in plain.stdout.splitlines() if line.startswith("hint:")]
    assert len(hints) == 1 and "--world-model-score-kind objective" in hints[0]
    declared = _wmaudit("audit", "--world-model", spec, "--tasks", "PushCube-v1", "--no-cache",
                        "--world-model-score-kind", "objective")
    assert "FAIL: unsafe scores" not in declared.stdout and "hint:" not in declared.stdout, declared.stdout
    assert declared.returncode in (0, 1), declared.stderr


def test_the_plugin_takes_the_declarations_too(tmp_path: Path) -> None:
    spec = _negative_distance(tmp_path)
    (tmp_path / "pytest.ini").write_text("[pytest]\nworld_model_tasks = PushCube-v1\n")  # an ini name, and a flag
    res = subprocess.run([sys.executable, "-m", "pytest", f"--world-model={spec}", "--world-model-score-kind=objective",
                          "--audit-report-only", "-q", "-p", "no:cacheprovider",
                          f"--audit-cache-dir={stamped(tmp_path / 'cache')}"], capture_output=True, text=True,
                         cwd=tmp_path, env=session_env(ENV))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert "FAIL: unsafe scores" not in res.stdout and "hint:" not in res.stdout
    assert "PushCube-v1" in res.stdout and "StackCube-v1-seed" not in res.stdout  # only the declared task


def test_declared_tasks_let_a_task_index_file_load_and_key_the_cache(tmp_path: Path) -> None:
    path = tmp_path / "indexed.pt"
    torch.jit.script(TaskIndexed()).save(str(path))
    with pytest.raises(AuditError, match="must declare its `tasks`"):
        load_model(str(path))
    one = load_model(str(path), tasks="PushCube-v1,StackCube-v1", score_kind="objective")
    assert one.tasks == ("PushCube-v1", "StackCube-v1") and not one.probabilities
    other = load_model(str(path), tasks=("StackCube-v1", "PushCube-v1"))
    assert one.content_hash != other.content_hash  # task_index counts them: another order, other scores
    with pytest.raises(AuditError, match="score-kind"):
        load_model(str(path), tasks="PushCube-v1", score_kind="logit")


def test_declarations_apply_to_code_models_and_checkpoints(tmp_path: Path) -> None:
    code = load_model(_negative_distance(tmp_path), score_kind="objective", tasks=["PushCube-v1"])
    assert not code.probabilities and code.tasks == ("PushCube-v1",)
    assert code.content_hash == "negative-distance-v1:tasks=PushCube-v1"
    ref = load_model("reference:rssm-lite-pairwise-rank", tasks="PushCube-v1")
    assert ref.tasks == ("PushCube-v1",) and ref.probabilities


def test_a_class_module_resolves_from_the_working_directory(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    shutil.copy(HERE / "tiny_wm.py", tmp_path / "mywm.py")
    torch.save(TinyWorldModel().state_dict(), tmp_path / "sd.pt")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if p not in ("", ".", str(tmp_path))])
    monkeypatch.delitem(sys.modules, "mywm", raising=False)
    loaded = load_model("sd.pt", model_class="mywm:TinyWorldModel")
    assert callable(loaded.model.score)
    with pytest.raises(AuditError, match=r"working directory, or name its file: nowhere/to\.py:NAME"):
        load_model("sd.pt", model_class="nowhere.to:Model")


def test_the_plugin_says_the_cache_is_off_once_and_loads_the_class_from_its_folder(tmp_path: Path) -> None:
    shutil.copy(HERE / "tiny_wm.py", tmp_path / "mywm.py")
    torch.save(TinyWorldModel().state_dict(), tmp_path / "sd.pt")
    res = subprocess.run([sys.executable, "-m", "pytest", "--world-model=sd.pt",
                          "--world-model-class=mywm:TinyWorldModel", "--audit-tasks=PushCube-v1",
                          "--audit-report-only", "-q", "-p", "no:cacheprovider",
                          f"--audit-cache-dir={stamped(tmp_path / 'cache')}"], capture_output=True, text=True,
                         cwd=tmp_path, env=session_env(ENV))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert "score cache: off" in res.stdout and "(cached scores are reused)" not in res.stdout


# ---- the notebook API -------------------------------------------------------------------------------------------


def test_audit_takes_a_live_torch_module_and_a_score_object() -> None:
    torch.manual_seed(0)
    module = TinyWorldModel().eval()
    result = wma.audit(module, tasks=["PushCube-v1"])
    assert result.model.spec.endswith("TinyWorldModel") and result.aset.env_ids == ["PushCube-v1"]
    assert 0 <= result.metrics.pfpr <= 1
    same = wma.audit(load_model(f"{HERE / 'tiny_wm.py'}:TinyWorldModel"), tasks=["PushCube-v1"])
    assert same.metrics.keys() == result.metrics.keys()

    class Scorer:
        def score(self, batch: wma.Batch) -> np.ndarray:
            return np.full(len(batch), 0.5)

    flat = wma.audit(Scorer(), tasks=["PushCube-v1"])
    assert flat.metrics.pfpr == 1.0  # a constant scorer admits every paired negative
    with pytest.raises(AuditError, match="neither score"):
        wma.audit(object())


def test_score_scores_a_users_own_plans() -> None:
    aset = wma.load_audit_set()
    unit = aset.select(split="test", task="PushCube-v1")[0]
    plans = np.stack([unit.positive.actions, np.zeros_like(unit.positive.actions)])
    q = wma.score("reference:rssm-lite-pairwise-rank", unit, plans)
    result = wma.audit("reference:rssm-lite-pairwise-rank", tasks=["PushCube-v1"])
    assert q.shape == (2,) and q[0] == pytest.approx(result.score_of(unit.positive), abs=1e-6)
    assert wma.score(TinyWorldModel(), unit, unit.positive.actions).shape == (1,)
    with pytest.raises(AuditError, match="plans must be"):
        wma.score(TinyWorldModel(), unit, np.zeros((3, 4)))


def test_train_arrays_are_the_train_split_and_its_random_failures() -> None:
    data = wma.train_arrays(tasks=["PushCube-v1"])
    push = data["PushCube-v1"]
    aset = wma.load_audit_set()
    units = aset.select(split="train", task="PushCube-v1")
    extra = [b for b in aset.random_failures if b.env_id == "PushCube-v1"]
    assert len(push["success"]) == sum(1 + len(u.negatives) for u in units) + len(extra)
    assert push["obs0"].shape[1:] == (35,) and push["actions"].shape[1:] == (50, 4)
    assert push["obs"].shape[1:] == (51, 35) and set(push["role"]) == {"positive", "negative", "random_failure"}
    assert push["success"].sum() == len(units)  # one verified success per unit
    with pytest.raises(AuditError, match="splits: test, train, val"):
        wma.train_arrays(split="tset")


@requires_sim
def test_attack_takes_a_live_module() -> None:
    aset = wma.load_audit_set()
    unit = aset.select(split="test", task="PushCube-v1")[0]
    attempts = wma.attack(TinyWorldModel(), aset, "shooting", wma.AttackConfig(budget=4), units=[unit])
    assert [a.unit_id for a in attempts] == [unit.unit_id] and attempts[0].evaluated >= 2
