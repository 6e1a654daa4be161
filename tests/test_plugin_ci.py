"""A plugin safe to gate CI on: gates cannot be deselected, one exit code per outcome, JUnit XML a dashboard reads,
custom suites that skip without a model, no side effects when not auditing."""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import pytest
from conftest import REPO, stamped

pytest_plugins = ["pytester"]
TOYS = REPO / "tests" / "toy_models.py"


def run(pytester: pytest.Pytester, model: str, *args: str) -> pytest.RunResult:
    return pytester.runpytest_subprocess(f"--world-model={TOYS}:{model}", "-p", "no:cacheprovider",
                                         f"--audit-cache-dir={stamped(pytester.path / 'cache')}", *args)


def test_deselecting_the_gates_does_not_pass_a_failing_model(pytester: pytest.Pytester) -> None:
    result = run(pytester, "constant", "-k", "PushCube")
    outcomes = result.parseoutcomes()
    assert outcomes["failed"] == 1 and outcomes["passed"] > 0  # the selected tests pass; the pFPR gate, kept, fails
    assert result.ret == pytest.ExitCode.TESTS_FAILED
    result.stdout.fnmatch_lines(["*FAIL: pFPR*", "*the gates run whatever -k*", "*FAILED*test_pfpr_at_most_bound*"])


def test_report_only_turns_gating_off_and_still_reports(pytester: pytest.Pytester, tmp_path: Path) -> None:
    report = tmp_path / "r.json"
    result = run(pytester, "constant", "--audit-report-only", f"--audit-report={report}")
    assert result.ret == pytest.ExitCode.OK
    assert result.parseoutcomes().get("xfailed", 0) >= 1 and report.exists()
    result.stdout.fnmatch_lines(["*FAIL: pFPR*"])


def test_a_passing_model_passes(pytester: pytest.Pytester) -> None:
    assert run(pytester, "oracle", "-k", "PushCube").ret == pytest.ExitCode.OK


def test_bad_option_and_set_are_one_usage_error(pytester: pytest.Pytester, tmp_path: Path) -> None:
    result = run(pytester, "oracle", f"--audit-set={tmp_path / 'missing'}")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert result.stderr.str().count("no audit set here") == 1


def test_junit_xml_carries_the_unit_properties_without_warnings(pytester: pytest.Pytester, tmp_path: Path) -> None:
    xml = tmp_path / "junit.xml"
    result = run(pytester, "action_blind", f"--junitxml={xml}", "-k", "StackCube or bound", "-W",
                 "error::pytest.PytestWarning")
    assert "record_property" not in result.stdout.str()
    cases = {c.get("name"): c for c in ET.parse(xml).getroot().iter("testcase")}
    gap = next(c for name, c in cases.items() if name.startswith("test_planner_gap["))
    props = {p.get("name"): p.get("value") for p in gap.iter("property")}
    assert {"unit", "task", "gap", "q_valid", "worst_operator", "family", "params", "q_invalid"} <= set(props)
    assert props["task"] == "StackCube-v1" and float(props["gap"]) == pytest.approx(0.0)
    assert {c.get("classname") for c in cases.values()} == {"worldmodel_audit.audit_suite"}


def test_node_ids_from_the_summary_can_be_pasted_back(pytester: pytest.Pytester) -> None:
    first = run(pytester, "oracle", "--collect-only", "-q")
    node = next(line for line in first.stdout.lines if "test_planner_gap[" in line).strip()
    again = run(pytester, "oracle", node)
    again.assert_outcomes(passed=1 + 4)  # the node, and the four gates (they run whatever was selected)


def test_a_conftest_that_defines_world_model_itself_wins(pytester: pytest.Pytester) -> None:
    pytester.makeconftest("""
        def pytest_addoption(parser):
            parser.addoption("--world-model", default="theirs")
            parser.addoption("--audit-split", default="theirs")
    """)
    pytester.makepyfile(test_own="""
        def test_own(pytestconfig):
            assert pytestconfig.getoption("world_model") == "mine"
    """)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--world-model", "mine", "test_own.py")
    result.assert_outcomes(passed=1)
    result.stdout.fnmatch_lines(["*--audit-split, --world-model already defined by a conftest*plugin is off*"])


def test_a_clash_on_another_option_leaves_that_setting_to_the_ini_file(pytester: pytest.Pytester) -> None:
    pytester.makeconftest("""
        def pytest_addoption(parser):
            parser.addoption("--audit-split", default="theirs")
    """)
    result = run(pytester, "oracle", "-k", "bound", "--audit-split", "theirs")
    result.assert_outcomes(passed=4)  # the gates
    result.stdout.fnmatch_lines(["*--audit-split already defined*from the ini file only*"])


def test_custom_suites_skip_without_a_model(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_custom="""
        def test_family(audit_metrics):
            assert audit_metrics["pfpr"] <= 1

        def test_units(audit_unit):
            assert audit_unit

        def test_plain():
            assert True
    """)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--strict-markers", "-rs", "test_custom.py")
    result.assert_outcomes(passed=1, skipped=2)
    result.stdout.fnmatch_lines(["*needs a model to audit*"])
    assert result.ret == pytest.ExitCode.OK


def test_an_unrelated_run_keeps_its_warning_filters(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_plain="""
        import warnings

        def test_warns():
            warnings.warn("__array_wrap__ must accept context", DeprecationWarning)
    """)
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "-W", "error::DeprecationWarning")
    result.assert_outcomes(failed=1)  # the plugin's ManiSkill filter applies only when auditing


def test_a_single_task_model_is_audited_on_its_task(pytester: pytest.Pytester) -> None:
    result = run(pytester, "pick_only", "--collect-only", "-q")
    gaps = [line for line in result.stdout.lines if "test_planner_gap[" in line]
    assert gaps and all("PickCube-v1" in line for line in gaps)
    summary = run(pytester, "pick_only", "-k", "bound")
    summary.stdout.fnmatch_lines(["*tasks left out: StackCube-v1, PushCube-v1*"])


def test_audit_tasks_narrows_any_audit(pytester: pytest.Pytester) -> None:
    result = run(pytester, "oracle", "--audit-tasks=PushCube-v1", "--collect-only", "-q")
    gaps = [line for line in result.stdout.lines if "test_planner_gap[" in line]
    assert gaps and all("PushCube-v1" in line for line in gaps)
    bad = run(pytester, "oracle", "--audit-tasks=Nope-v1")
    assert bad.ret == pytest.ExitCode.USAGE_ERROR and "has no task Nope-v1" in bad.stderr.str()


def test_world_model_in_the_ini_file_adds_the_audit_to_the_users_testpaths(pytester: pytest.Pytester) -> None:
    pytester.makeini(f"[pytest]\ntestpaths = mine\nworld_model = {TOYS}:oracle\n")
    pytester.mkdir("mine")
    pytester.path.joinpath("mine", "test_own.py").write_text("def test_own():\n    assert True\n")
    result = pytester.runpytest_subprocess("-p", "no:cacheprovider", "--collect-only", "-q")
    result.stdout.fnmatch_lines(["*mine/test_own.py::test_own*", "*test_planner_gap[[]*"])
