"""One home for each shared service (the public API, the plug-in loader, defaults, markers, report physics), and the
package's stages: what the root holds, which stage each module lives in, one meaning per module name."""

from __future__ import annotations

import ast
import inspect
import subprocess
import sys
from collections import defaultdict
from pathlib import Path
from types import SimpleNamespace

import pytest

import worldmodel_audit as wma
from worldmodel_audit.core import defaults, entrypoints
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.evaluation import metrics
from worldmodel_audit.interventions import Operator
from worldmodel_audit.interventions.operators import BUILTIN_OPERATORS
from worldmodel_audit.tasks import Task
from worldmodel_audit.tasks.registry import BUILTIN_TASKS

pytest_plugins = ["pytester"]


def test_every_public_name_resolves_and_importing_the_package_stays_light() -> None:
    for name in wma.__all__:
        assert getattr(wma, name) is not None, name
    code = ("import sys, worldmodel_audit; heavy = {'torch', 'hypothesis', 'mani_skill', 'matplotlib'} & "
            "set(sys.modules); print(sorted(heavy))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


class _EntryPoint:
    def __init__(self, name: str, obj: object, dist: str):
        self.name, self._obj, self.dist = name, obj, SimpleNamespace(name=dist)

    def load(self) -> object:
        return self._obj


def _with_entry_points(monkeypatch: pytest.MonkeyPatch, *eps: _EntryPoint) -> None:
    monkeypatch.setattr(entrypoints, "entry_points", lambda group: list(eps))


def test_a_name_registered_twice_is_an_error_naming_both_distributions(monkeypatch: pytest.MonkeyPatch) -> None:
    clash = BUILTIN_TASKS[0].__class__(**{**BUILTIN_TASKS[0].__dict__})  # same env id, another object
    _with_entry_points(monkeypatch, _EntryPoint("mine", clash, "my-tasks"))
    with pytest.raises(AuditError, match=r"registered twice: by worldmodel-audit \(built in\) and by my-tasks"):
        entrypoints.load_plugins("g", Task, lambda t: t.env_id, BUILTIN_TASKS)
    op = BUILTIN_OPERATORS[0]
    _with_entry_points(monkeypatch, _EntryPoint("a", [op.__class__(**{**op.__dict__})], "pkg-a"))
    with pytest.raises(AuditError, match="pkg-a"):
        entrypoints.load_plugins("g", Operator, lambda o: o.name, BUILTIN_OPERATORS)


def test_tasks_and_operators_share_the_duplicate_policy(monkeypatch: pytest.MonkeyPatch) -> None:
    op = BUILTIN_OPERATORS[0]
    twin = op.__class__(**{**op.__dict__})
    _with_entry_points(monkeypatch, _EntryPoint("x", twin, "pkg-x"), _EntryPoint("y", twin, "pkg-y"))
    assert entrypoints.load_plugins("g", Operator, lambda o: o.name)[op.name] is twin  # the same object twice
    _with_entry_points(monkeypatch, _EntryPoint("x", "not an operator", "pkg-x"))
    with pytest.raises(AuditError, match=r"pkg-x .* is not a worldmodel_audit Operator"):
        entrypoints.load_plugins("g", Operator, lambda o: o.name)


def test_the_metrics_module_defaults_match_the_library_defaults() -> None:
    """metrics.py is standalone numpy, so it repeats two defaults; they must agree with `defaults`."""
    params = inspect.signature(metrics.audit_metrics).parameters
    assert params["beta"].default == defaults.BETA
    assert params["split"].default == defaults.SPLIT
    assert inspect.signature(metrics.threshold_at_retention).parameters["beta"].default == defaults.BETA


def test_labels_follow_beta() -> None:
    assert defaults.beta_label(0.95) == "95"
    assert defaults.beta_label(0.975) == "97.5"
    assert defaults.beta_label(0.9) == "90"


def test_registered_tasks_get_markers_under_strict_markers(pytester: pytest.Pytester) -> None:
    """The example plug-in's PullCube-v1 gets its marker like the built-in tasks (no PytestUnknownMarkWarning)."""
    pytest.importorskip("wmaudit_extra_tasks")
    pytester.makepyfile(test_marks="""
        import pytest

        @pytest.mark.pullcube
        @pytest.mark.stackcube
        @pytest.mark.release_support
        def test_marked():
            pass
    """)
    result = pytester.runpytest("--world-model=reference:rssm-lite-pairwise-rank", "--strict-markers", "-p",
                                "no:cacheprovider", "test_marks.py", "-W", "error::pytest.PytestUnknownMarkWarning")
    result.assert_outcomes(passed=1 + 3, failed=1)  # the marked test, and the audit's gates (its pFPR fails)


def test_report_renders_a_counterexample_on_its_own_physics(monkeypatch: pytest.MonkeyPatch) -> None:
    from worldmodel_audit.present import report

    seen = []
    monkeypatch.setattr(report, "_filmstrip",
                        lambda env_id, seed, branches, source, bar: seen.append(source.sim_backend) or "")
    cx = SimpleNamespace(unit_id="u", operator="op", params={}, score_valid=0.1, score_invalid=0.9, mode="planner",
                         model={"spec": "m"}, env_id="PushCube-v1", seed=1, sim_backend="gpu", control_mode=None,
                         test_id="t",
                         valid_actions_array=lambda: None, actions_array=lambda: None)
    report._counterexample_section([cx], filmstrips=True, bar=SimpleNamespace(update=lambda: None))
    assert seen == ["gpu"]


PACKAGE = Path(wma.__file__).parent
ROOT_MODULES = ("api", "cli", "starter")  # beside the facade at the root: the notebook API, `wmaudit`, `wmaudit init`
STAGES = ("core", "tasks", "interventions", "sim", "dataset", "models", "evaluation", "store", "search", "planning",
          "engine", "present")  # bottom first: the data flow
PLACED = {  # where each module of the shared helpers and of the former search/ lives now
    "core": ("errors", "version", "defaults", "fileio", "provenance", "progress", "threads", "entrypoints",
             "validation", "usercode"),
    "store": ("corpus", "counterexample", "counterexample_schema", "entries", "folders", "merge", "starts"),
    "search": ("intervention", "outcome", "strategies", "operator_search", "boundary", "saved"),
    "planning": ("planners", "attack", "closed_loop", "oracle", "plan_shrink"),
    "engine": ("labeling", "mining", "dagger"),
}
LIGHT = ("core", "store", "planning", "engine")  # their __init__ imports nothing: one module never drags in the rest
SHARED_NAMES = {"registry"}  # each stage's registry of its own plug-ins: one meaning in every stage


def test_the_package_root_holds_the_stages_and_nothing_loose() -> None:
    found = {p.stem for p in PACKAGE.glob("*.py")} | {p.name for p in PACKAGE.iterdir() if (p / "__init__.py").exists()}
    assert found == {"__init__", *ROOT_MODULES, *STAGES}


def test_the_stages_are_the_layers_bottom_first() -> None:
    from test_layers import LAYERS

    assert [name for names in LAYERS for name in names if name not in (*ROOT_MODULES, "pytest_plugin")] == list(STAGES)


def test_each_module_lives_in_its_stage() -> None:
    missing = [f"{stage}/{m}.py" for stage, modules in PLACED.items() for m in modules
               if not (PACKAGE / stage / f"{m}.py").is_file()]
    assert missing == []


def test_the_new_stages_init_imports_nothing() -> None:
    for stage in LIGHT:
        tree = ast.parse((PACKAGE / stage / "__init__.py").read_text())
        assert not [n for n in ast.walk(tree) if isinstance(n, ast.Import | ast.ImportFrom)], stage


def test_no_two_modules_share_a_name() -> None:
    """One name, one meaning: the λ search's replay-and-score module is `search.outcome`, so `verdict` is only the
    run's gates (`evaluation.verdict`). The CLI's own modules are named after its subcommands and are left out."""
    by_name: dict[str, list[str]] = defaultdict(list)
    for p in sorted(PACKAGE.rglob("*.py")):
        rel = p.relative_to(PACKAGE)
        if p.name != "__init__.py" and rel.parts[0] != "cli":
            by_name[p.stem].append(str(rel))
    assert {name: where for name, where in by_name.items() if len(where) > 1 and name not in SHARED_NAMES} == {}
