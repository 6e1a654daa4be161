"""`pytest --world-model=SPEC --audit-planner ...`: per-unit attack tests, the exploit-rate gate, counterexamples
saved and replayed as regression tests, and xdist giving the serial result."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import REPO, requires_sim, stamped

pytest_plugins = ["pytester"]
TOYS = REPO / "tests" / "toy_models.py"
PICK = ("--audit-tasks", "PickCube-v1")
pytestmark = [requires_sim, pytest.mark.sim, pytest.mark.slow]


def run(pytester: pytest.Pytester, model: str, *args: str, cache: str = "cache") -> pytest.RunResult:
    return pytester.runpytest_subprocess(f"--world-model={TOYS}:{model}", "-p", "no:cacheprovider",
                                         f"--audit-cache-dir={stamped(pytester.path / cache)}", *args)


def test_a_faithful_model_survives_the_planner_and_the_session_passes(pytester: pytest.Pytester) -> None:
    result = run(pytester, "faithful", "--audit-planner", "cem", "--audit-planner-budget", "33", *PICK)
    outcomes = result.parseoutcomes()
    assert result.ret == pytest.ExitCode.OK, result.stdout.str()[-3000:]
    assert outcomes["passed"] >= 7 + 1 + 7  # gap tests, the exploit gate, one attack test per PickCube test unit
    result.stdout.fnmatch_lines(["*PASS: planner cem (warm start) exploit rate = 0.000*realized success 1.000*"])


def test_an_exploited_model_fails_with_the_shrunk_pick_and_a_replayable_counterexample(
        pytester: pytest.Pytester) -> None:
    planner = f"{TOYS}:open_gripper"
    first = run(pytester, "planted", "--audit-planner", planner, "--audit-planner-budget", "2",
                "--audit-planner-shrink-budget", "16", *PICK, "-k", "planner_attack or exploit_rate",
                "--audit-report", "report.json", "--audit-corpus", "corpus")
    assert first.ret == pytest.ExitCode.TESTS_FAILED
    first.stdout.fnmatch_lines([
        "*_ test_planner_attack[[]PickCube-v1-seed*-open-gripper[]] _*",
        "*open-gripper from a warm start picked a plan the model scores q = 0.9900 >= q(a+) = 0.5000, yet the "
        "simulator says success = False*",
        "*shrunk toward a+ (* replays*): alpha = *changed steps*", "*saved: corpus/*planner-open-gripper*.json",
        "*replay: wmaudit replay corpus/*", "*FAIL: planner open-gripper (warm start) exploit rate = 1.000*",
        "*FAILED*test_planner_attack[[]PickCube-v1-seed*-open-gripper[]]*"])
    assert "shrunk toward a+" in first.stdout.str() and "20 changed steps" in first.stdout.str()  # the planted EDGE
    doc = json.loads((pytester.path / "report.json").read_text())["planner_attack"]
    assert doc["metrics"]["exploit_rate"]["value"] == 1.0 and len(doc["starts"]) == 7
    assert all(s["exploited"] and s["shrunk"]["changed_steps"] for s in doc["starts"])
    saved = sorted((pytester.path / "corpus").glob("*/*.json"))  # in the model's folder of the corpus
    assert len(saved) == 7 and json.loads(saved[0].read_text())["found_by"] == "planner:open-gripper"
    # a later run without a planner: the corpus is its regression suite
    again = run(pytester, "planted", *PICK, "-k", "counterexample", "--audit-corpus", "corpus")
    # and the gates: planted fails pFPR, invalid selection and the saved counterexamples' regression gate
    again.assert_outcomes(failed=7 + 2 + 1, passed=2)
    again.stdout.fnmatch_lines(["*planner-open-gripper*still scores q(a-) = 0.9900 >= q(a+) = 0.5000*"])
    # another model: planted's counterexamples are its tests only as the transfer suite, asked for
    fixed = run(pytester, "faithful", *PICK, "-k", "counterexample", "--audit-corpus", "corpus", "--audit-transfer")
    fixed.assert_outcomes(passed=7 + 4 + 1)  # and the transfer gate


def test_xdist_gives_the_serial_attack(pytester: pytest.Pytester) -> None:
    args = ("--audit-planner", "shooting", "--audit-planner-budget", "9", "--audit-tasks", "PushCube-v1",
            "--audit-planner-shrink-budget", "4", "-k", "planner_attack or exploit_rate")
    # each run its own fresh cache folder: neither reads the other's attempts, while within the xdist run the
    # workers and the controller share theirs (as a user's run does), instead of each attacking every unit again
    serial = run(pytester, "planted", *args, "--audit-report", "serial.json", cache="serial-cache")
    spread = run(pytester, "planted", *args, "-n", "2", "--audit-report", "xdist.json", cache="xdist-cache")
    assert [serial.parseoutcomes().get(k) for k in ("passed", "failed")] == [
        spread.parseoutcomes().get(k) for k in ("passed", "failed")]
    starts = [json.loads(Path(pytester.path / f).read_text())["planner_attack"]["starts"]
              for f in ("serial.json", "xdist.json")]
    assert starts[0] == starts[1] and len(starts[0]) == 7
    spread.stdout.fnmatch_lines(["worldmodel-audit: planner attack: 7 starts on 2 workers",
                                 "worldmodel-audit: planner attack: 7/7 starts in *"])
    assert "planner attack: 7" not in serial.stdout.str()  # -n only: a serial run shows pytest's own output


def test_closed_loop_episodes_gate_and_become_regression_tests(pytester: pytest.Pytester) -> None:
    """`--audit-loop closed`: one MPC episode per unit, failing ones saved and replayed as regression tests, and
    the planning-gap gate against the oracle (cold start, a tiny oracle budget)."""
    model = "--world-model=reference:rssm-lite-pairwise-rank"
    args = ("-p", "no:cacheprovider", f"--audit-cache-dir={stamped(pytester.path / 'cache')}", "--audit-tasks",
            "PushCube-v1", "--audit-planner", "cem", "--audit-planner-start", "cold", "--audit-planner-budget", "9",
            "--audit-loop", "closed", "--audit-replan-every", "25", "--audit-replan-budget", "9",
            "--audit-corpus", "corpus")
    first = pytester.runpytest_subprocess(model, *args, "--audit-max-planning-gap", "1", "--audit-oracle-budget",
                                          "3", "-k", "planner_attack", "--audit-report", "r.json")
    outcomes = first.parseoutcomes()
    gates = 4 + 1 + 1 + 1  # the audit's four, the exploit-rate, closed-loop failure and planning-gap gates join -k
    assert outcomes.get("passed", 0) + outcomes.get("failed", 0) == 7 + gates  # and 7 episodes
    for gate in ("*: planner cem (cold start) closed loop K=25 failure rate = *over * verified starts*",
                 "*: planner cem (cold start) planning gap = *paired t*"):  # the summary: passing gates first
        first.stdout.fnmatch_lines([gate])
    assert len(list((pytester.path / "cache" / "episodes").glob("*.json"))) == 7  # which read the cached episodes
    (loop,) = json.loads((pytester.path / "r.json").read_text())["closed_loop"]  # as `wmaudit attack --json` has it
    assert loop["metrics"]["closed_loop_success"]["n"] == 7 and loop["planning_gap"]["n"] == 7
    assert len(loop["episodes"]) == 7 and loop["oracle"]["scorer"] == "normalized_dense"
    failed = [line for line in first.outlines if line.startswith("FAILED") and "test_planner_attack[" in line]
    saved = sorted((pytester.path / "corpus").glob("*/*closedloop-cem-k25*.json"))
    assert len(saved) == len(failed)  # every failing episode is a counterexample
    if not saved:
        return
    doc = json.loads(saved[0].read_text())
    assert doc["extra"]["closed_loop"]["replan_every"] == 25 and len(doc["actions"]) == 50
    again = pytester.runpytest_subprocess(model, *args[:5], "--audit-corpus", "corpus", "-k", "counterexample")
    rechecks = [line for line in again.outlines if line.startswith("FAILED") and "test_counterexample[" in line]
    assert len(rechecks) == len(saved)  # the same loop with the same model fails the same way
    again.stdout.fnmatch_lines(["*the closed loop (cem, cold start, replanning every 25 steps*still fails*"])
