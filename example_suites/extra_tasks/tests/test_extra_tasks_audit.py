"""The plug-in's tasks work wherever the built-in ones do: build, verify, audit, the pytest plugin, search, render.

    pip install -e example_suites/extra_tasks && pytest example_suites/extra_tasks/tests
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from worldmodel_audit import search
from worldmodel_audit.dataset.build import BuildConfig, Builder
from worldmodel_audit.dataset.format import AuditSet, load
from worldmodel_audit.dataset.verify import verify
from worldmodel_audit.evaluation import audit
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.present import render
from worldmodel_audit.tasks import get_task

TASKS = ("PullCube-v1", "StackPyramid-v1")


class Oracle:
    """Scores the stored valid branches 1 and everything else 0 (a perfect model, for the pipeline check)."""

    content_hash = "extra-tasks-oracle"

    def __init__(self, set_path: str) -> None:
        aset = load(set_path, verify=False)
        self.valid = {(b.env_id, b.seed): b.actions for b in aset.branches if b.role == "positive"}

    def score(self, batch: Batch) -> np.ndarray:
        return np.array([float(np.array_equal(a, self.valid.get((batch.env_id, int(s)))))
                         for s, a in zip(batch.seeds, batch.actions, strict=True)])


class Constant:
    content_hash = "extra-tasks-constant"

    def score(self, batch: Batch) -> np.ndarray:
        return np.full(len(batch), 0.5)


@pytest.fixture(scope="session")
def extra_set(tmp_path_factory: pytest.TempPathFactory) -> AuditSet:
    out = tmp_path_factory.mktemp("extra") / "set"
    # no perturbed-start draws: fragility is the core suite's to test (test_admission, test_build); a draw per
    # branch doubled this build's and the verify's replays. Five bases a task (the fewest the test below asks for;
    # 3/1/1 over train, val, test) and one random failure a task, not one per base: every stage of a build on the
    # plug-in's tasks with the fewest replays (each a full horizon: 130 steps on StackPyramid), which the verify
    # below replays again.
    config = BuildConfig(tasks=TASKS, bases_per_task=5, random_failures_per_task=1, fragility_draws=0)
    Builder(config, out, workers=2, progress=False).run()  # spawned workers: the tasks resolve by entry point there
    return load(out)


def test_tasks_and_operators_come_from_entry_points() -> None:
    for env_id in TASKS:
        task = get_task(env_id)
        assert task.make_expert.__module__.startswith("wmaudit_extra_tasks")
        families = {get_operator(name).family for name in task.operators}
        assert len(families) >= 3, (env_id, families)


def test_build_admits_units_with_verified_negatives(extra_set: AuditSet) -> None:
    for env_id in TASKS:
        units = extra_set.select(task=env_id)
        assert len(units) >= 5, env_id  # the experts solve nearly every seed
        assert all(u.positive.success and u.negatives for u in units)
        assert all(not b.success for u in units for b in u.negatives)
        assert len({f for u in units for f in u.families}) >= 3
    assert {u.split for u in extra_set.units.values()} == {"train", "val", "test"}


def test_verify_replays_every_branch_bitwise(extra_set: AuditSet) -> None:
    # in this process (the build ran in spawned workers): no second pool importing ManiSkill and making both envs
    result = verify(extra_set, workers=1, progress=False, fragility_draws=0)
    assert result.label_agreement == 1.0 and result.data_agreement == 1.0


def test_audit_separates_a_perfect_model_from_a_constant_one(extra_set: AuditSet) -> None:
    oracle = LoadedModel(Oracle(str(extra_set.path)), "oracle", Oracle.content_hash)
    good = audit.evaluate(oracle, extra_set, score_audit_set(oracle, extra_set))
    constant = LoadedModel(Constant(), "constant", Constant.content_hash)
    bad = audit.evaluate(constant, extra_set, score_audit_set(constant, extra_set))
    assert good.passed and good.metrics["pfpr"] == 0.0
    assert not bad.passed and bad.metrics["pfpr"] == 1.0


def test_the_pytest_plugin_audits_the_set(extra_set: AuditSet, tmp_path: Path) -> None:
    spec = tmp_path / "models.py"
    spec.write_text(f"import sys\nsys.path.insert(0, {str(Path(__file__).parent)!r})\n"
                    "from test_extra_tasks_audit import Oracle\n"
                    f"def oracle():\n    return Oracle({str(extra_set.path)!r})\n")
    run = subprocess.run([sys.executable, "-m", "pytest", f"--world-model={spec}:oracle",
                          f"--audit-set={extra_set.path}", "-q", "-p", "no:cacheprovider",
                          f"--audit-cache-dir={tmp_path / 'cache'}"], capture_output=True, text=True, cwd=tmp_path)
    assert run.returncode == 0, run.stdout[-3000:]
    assert "PASS: every bound holds" in run.stdout


def test_search_and_render_work_on_a_registered_task(extra_set: AuditSet, tmp_path: Path) -> None:
    constant = LoadedModel(Constant(), "constant", Constant.content_hash)
    res = search.search(constant, extra_set, search.SearchConfig("pull-direction", task="PullCube-v1", split="train",
                                                                 budget=4))
    assert res.sim_calls >= 1 and sum(res.outcomes.values()) == res.sim_calls
    unit = extra_set.select(task="StackPyramid-v1")[0]
    out = render.render_to(tmp_path / "pyramid.png", unit.env_id, unit.seed,
                           render.branch_choices(unit, unit.negatives[0].operator))
    assert out.stat().st_size > 10_000
