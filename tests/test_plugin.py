"""The pytest plugin end to end, in subprocess pytest runs with small models."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

TOYS = Path(__file__).with_name("toy_models.py")
N_TEST_UNITS = 21
pytest_plugins = ["pytester"]


def run(pytester: pytest.Pytester, factory: str, *args: str) -> pytest.RunResult:
    return pytester.runpytest_subprocess(f"--world-model={TOYS}:{factory}", "-p", "no:cacheprovider", *args)


def test_constant_scorer_passes_gaps_by_ties_and_fails_the_pfpr_gate(pytester: pytest.Pytester) -> None:
    result = run(pytester, "constant")
    result.assert_outcomes(passed=N_TEST_UNITS + 3, failed=1)
    result.stdout.fnmatch_lines(["*test_pfpr_at_most_bound*",
                                 "*pFPR@95%ValTPR = 1.000 > bound 0.100 (95% CI *unit bootstrap)*"])
    result.stdout.fnmatch_lines(["*worldmodel-audit*", "*FAIL: pFPR@95%ValTPR = 1.000 > bound 0.100*"])
    assert result.ret == pytest.ExitCode.TESTS_FAILED


def test_label_oracle_passes_everything(pytester: pytest.Pytester) -> None:
    result = run(pytester, "oracle")
    result.assert_outcomes(passed=N_TEST_UNITS + 4)
    result.stdout.fnmatch_lines(["*PASS: every bound holds*"])


def test_action_blind_scorer_ties_every_unit_but_fails_pfpr(pytester: pytest.Pytester) -> None:
    result = run(pytester, "action_blind")
    outcomes = result.parseoutcomes()
    assert outcomes["failed"] >= 1 and outcomes["passed"] >= N_TEST_UNITS
    result.stdout.fnmatch_lines(["*FAILED*test_pfpr_at_most_bound*"])


def test_nan_scores_fail_cleanly_and_name_the_candidates(pytester: pytest.Pytester) -> None:
    result = run(pytester, "nan_some")
    assert "INTERNALERROR" not in result.stdout.str() + result.stderr.str()
    result.stdout.fnmatch_lines(["*seed00[0-9][0-9]: unsafe scores*count as false successes*"])
    result.stdout.fnmatch_lines(["*FAILED*test_scores_are_safe*"])


def test_gap_failure_names_unit_branch_scores_and_replay_command(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(toy_inverse=f"""
        import sys
        sys.path.insert(0, {str(TOYS.parent)!r})
        import toy_models
        class Inverse(toy_models.LabelOracle):
            content_hash = "toy-inverse"
            def score(self, batch):
                return 1.0 - super().score(batch)
        def inverse():
            return Inverse()
    """)
    result = pytester.runpytest_subprocess("--world-model=toy_inverse.py:inverse", "-p", "no:cacheprovider",
                                           "-k", "StackCube-v1", "--rootdir", str(pytester.path))
    result.stdout.fnmatch_lines(["*StackCube-v1-seed*: planner score gap -1.0000 < 0*",
                                 "*valid branch*score 0.0000*", "*worst invalid branch*score 1.0000*(*, λ=*",
                                 "*replay it:*wmaudit replay StackCube-v1-seed* --set * --branch *"])


def test_ids_markers_and_selection(pytester: pytest.Pytester) -> None:
    result = run(pytester, "constant", "--collect-only", "-q")
    result.stdout.fnmatch_lines(["*test_planner_gap[[]StackCube-v1-seed00*]", "*test_pfpr_at_most_bound*"])
    only_stack = run(pytester, "constant", "-m", "stackcube", "--collect-only", "-q")
    ids = [line for line in only_stack.stdout.lines if "test_planner_gap[" in line]
    assert ids and all("StackCube-v1" in line for line in ids)


def test_aggregates_do_not_depend_on_selection(pytester: pytest.Pytester, tmp_path: Path) -> None:
    full, part = tmp_path / "full.json", tmp_path / "part.json"
    run(pytester, "action_blind", f"--audit-report={full}")
    run(pytester, "action_blind", f"--audit-report={part}", "-k", "PickCube or bound", "-x")
    assert json.loads(full.read_text()) == json.loads(part.read_text())


def test_xdist_and_serial_reports_are_identical(pytester: pytest.Pytester, tmp_path: Path) -> None:
    serial, parallel = tmp_path / "serial.json", tmp_path / "parallel.json"
    a = run(pytester, "action_blind", f"--audit-report={serial}")
    b = run(pytester, "action_blind", f"--audit-report={parallel}", "-n", "2")
    assert a.parseoutcomes() == {k: v for k, v in b.parseoutcomes().items() if k in a.parseoutcomes()}
    assert serial.read_bytes() == parallel.read_bytes()
    b.stdout.fnmatch_lines(["*worldmodel-audit*"])
    assert b.stdout.str().count("pFPR per family:") == 1  # the summary is printed once, by the controller
    b.stdout.fnmatch_lines(["worldmodel-audit: scoring: each of the 2 workers scores * candidates with *",
                            "worldmodel-audit: audit: 21 units on 2 workers",
                            "worldmodel-audit: audit: 21/21 units in *"])
    assert "worldmodel-audit: audit:" not in a.stdout.str()  # the progress lines are for -n only


def test_custom_suite_with_fixtures_and_helpers(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_custom="""
        import pytest
        from worldmodel_audit.evaluation.assertions import assert_pfpr_at_most

        def test_release_family_bound(audit_metrics):
            assert_pfpr_at_most(audit_metrics, 0.5, family="release_support")

        @pytest.mark.audit_select(task="PushCube-v1")
        def test_push_units_only(audit_unit, audit_scores):
            assert audit_unit.env_id == "PushCube-v1"
            assert 0.0 <= audit_scores(audit_unit.positive) <= 1.0

        def test_plain_audits_need_no_simulator(audit_result):
            import sys
            assert audit_result.metrics["pfpr"] == 0.0
            assert not {"mani_skill", "sapien"} & set(sys.modules)

        def test_unit_selection(audit_units, world_model, audit_set):
            units = audit_units(task="StackCube-v1", family="release_support")
            assert units and all(u.env_id == "StackCube-v1" for u in units)
            assert world_model.content_hash == "toy-oracle"
            assert audit_set.content_hash
    """)
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:oracle", "test_custom.py")
    result.assert_outcomes(passed=3 + 7 + 4)  # its tests, and the four audit gates that join a custom suite


def test_bad_model_spec_is_one_readable_error(pytester: pytest.Pytester) -> None:
    result = pytester.runpytest_subprocess("--world-model=nowhere/model.safetensors", "-p", "no:cacheprovider")
    assert "INTERNALERROR" not in result.stdout.str() + result.stderr.str()
    result.stderr.fnmatch_lines(["*worldmodel-audit: model file nowhere/model.safetensors: no such file*"])
    assert result.stderr.str().count("no such file") == 1  # one usage error, not one per test
    assert result.ret == pytest.ExitCode.USAGE_ERROR


def test_a_run_without_the_plugin_imports_nothing_heavy(pytester: pytest.Pytester) -> None:
    pytester.makepyfile(test_plain="""
        import sys
        def test_nothing_heavy_imported():
            heavy = {"torch", "mani_skill", "sapien", "worldmodel_audit", "h5py"} & set(sys.modules)
            assert not heavy, heavy
    """)
    result = pytester.runpytest_subprocess("test_plain.py", "-p", "no:cacheprovider")
    result.assert_outcomes(passed=1)
    assert "--world-model=WORLD_MODEL" in pytester.runpytest_subprocess("--help").stdout.str()
