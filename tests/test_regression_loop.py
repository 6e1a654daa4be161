"""The regression loop tells one truth (issue 34, items 1 and 2, findings 1-5): counterexamples belong to the model
that was fooled, the saved ones are a gate of the one verdict, --audit-report-only reports them, one exploit is one
failing test, no phantom gates, one tie policy."""

from __future__ import annotations

import html
import json
import os
import re
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, requires_sim, session_env, stamped

from worldmodel_audit import search
from worldmodel_audit.evaluation import metrics
from worldmodel_audit.evaluation.verdict import AT_MOST, Gate, Verdict
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.store import corpus

TOYS = REPO / "tests" / "toy_models.py"
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO)]), "PYTHONWARNINGS": "ignore"}
PLANNER = (f"--audit-planner={TOYS}:open_gripper_off_set", "--audit-planner-budget=2",
           "--audit-planner-shrink-budget=2")


def _pytest(cwd: Path, model: str, *args: str, render: bool = False) -> tuple[subprocess.CompletedProcess, dict]:
    """One run of the plugin on PickCube with every output written, the HTML report's filmstrips only if `render`
    (they replay and render, ~10 s a run; what these tests compare is the report's text); (the process, its
    JSON report)."""
    for name in ("r.json", "r.html", "j.xml"):
        (cwd / name).unlink(missing_ok=True)
    res = subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                          f"--audit-cache-dir={stamped(cwd / 'c')}",
                          f"--world-model={TOYS}:{model}", "--audit-tasks=PickCube-v1", "--audit-corpus=corpus",
                          "--audit-report=r.json", "--audit-html=r.html", "--junitxml=j.xml", "-rA", *args,
                          *(() if render else ("--audit-no-render",))],
                         capture_output=True, text=True, cwd=cwd, env=session_env(ENV))
    return res, json.loads((cwd / "r.json").read_text())


def _agree(cwd: Path, res: subprocess.CompletedProcess, doc: dict, passes: bool, exit_code: int | None = None) -> None:
    """The five outputs tell one verdict: exit code, terminal status line, JSON, HTML status line, JUnit gate cases."""
    out = res.stdout + res.stderr
    assert res.returncode == (exit_code if exit_code is not None else 0 if passes else 1), out[-4000:]
    verdict = doc["verdict"]
    assert doc["passed"] is passes and verdict["passed"] is passes and (doc["failures"] == []) is passes
    assert verdict["status"] in res.stdout.splitlines()
    page = re.search(r'<p class="(pass|fail)" id="status">(.*?)</p>', (cwd / "r.html").read_text(), re.S)
    assert page and html.unescape(page.group(2)) == verdict["status"]
    suite = ET.parse(cwd / "j.xml").getroot().find("testsuite")
    gates = {}
    for case in suite.iter("testcase"):
        props = {p.get("name"): p.get("value") for p in case.iter("property")}
        if "gate" in props:
            gates[props["gate"]] = props["passed"] == "true"
    assert gates == {g["name"]: g["passed"] for g in verdict["gates"]}  # every gate a JUnit case, agreeing
    assert "NOTSET" not in out and not [c for c in suite.iter("testcase") if "NOTSET" in c.get("name")]  # no phantom
    failing = [line for line in res.stdout.splitlines() if line.startswith("FAIL: ")]
    assert len(failing) == len(set(failing))  # one line per failing gate


def _failed(res: subprocess.CompletedProcess, test: str) -> list[str]:
    return [line for line in res.stdout.splitlines() if line.startswith("FAILED") and f"{test}[" in line]


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
def test_two_models_each_keep_their_own_exploits_and_every_output_agrees(tmp_path: Path) -> None:
    """The Done-when scenario: A's exploits saved, then model B: B's saved beside A's, A's no regression test of B's
    unless --audit-transfer; every run's five outputs agree; report-only reports; one exploit fails once."""
    a_run, a_doc = _pytest(tmp_path, "blind_a", *PLANNER, render=True)
    _agree(tmp_path, a_run, a_doc, passes=False)
    assert 'id="fig-worst-0"' in (tmp_path / "r.html").read_text()  # filmstrips unless --audit-no-render
    exploited = _failed(a_run, "test_planner_attack")
    folders = sorted(p.name for p in (tmp_path / "corpus").iterdir())
    assert exploited and len(folders) == 1  # A's exploits, in A's folder
    a_files = {p.name: p.read_bytes() for p in (tmp_path / "corpus" / folders[0]).glob("*.json")}
    assert len(a_files) == len(exploited)

    # finding 1: a model that passes every audit gate, with saved exploits of its own: the verdict says FAIL
    regress, r_doc = _pytest(tmp_path, "blind_a")
    _agree(tmp_path, regress, r_doc, passes=False)
    assert 'id="fig-worst-0"' not in (tmp_path / "r.html").read_text()  # --audit-no-render: no filmstrip
    assert "no filmstrips: --audit-no-render" in regress.stdout
    assert len(_failed(regress, "test_counterexample")) == len(a_files)
    gate = next(g for g in r_doc["verdict"]["gates"] if g["name"] == "regressions")
    assert gate["figure"] == len(a_files) and not gate["passed"]
    assert all(g["passed"] for g in r_doc["verdict"]["gates"] if g["name"] != "regressions")
    # finding 2: --audit-report-only reports every failure, regression cases included, and exits 0
    report_only, ro_doc = _pytest(tmp_path, "blind_a", "--audit-report-only")
    _agree(tmp_path, report_only, ro_doc, passes=False, exit_code=0)
    assert " failed" not in report_only.stdout.splitlines()[-1]

    # finding 3: model B: A's counterexamples are not its regression tests; B passes
    b_clean, b_doc = _pytest(tmp_path, "blind_b")
    _agree(tmp_path, b_clean, b_doc, passes=True)
    assert not _failed(b_clean, "test_counterexample") and "test_counterexample[" not in b_clean.stdout
    assert "not replayed (--audit-transfer replays them)" in b_clean.stdout
    b_run, b_attack = _pytest(tmp_path, "blind_b", *PLANNER)
    _agree(tmp_path, b_run, b_attack, passes=False)
    assert len(sorted((tmp_path / "corpus").iterdir())) == 2  # B's beside A's
    assert {p.name: p.read_bytes() for p in (tmp_path / "corpus" / folders[0]).glob("*.json")} == a_files
    b_folder = next(p for p in (tmp_path / "corpus").iterdir() if p.name != folders[0])
    assert len(list(b_folder.glob("*.json"))) == len(_failed(b_run, "test_planner_attack"))
    assert all(json.loads(p.read_text())["model"]["content_hash"] == "toy-blind-off-set-b"
               for p in b_folder.glob("*.json"))
    assert "toy_models.py:blind_a" not in (tmp_path / "r.html").read_text()  # B's report lists none of A's
    # the transfer suite, asked for: A's counterexamples against B, under their own test and gate names
    transfer, t_doc = _pytest(tmp_path, "blind_b", "--audit-transfer")
    _agree(tmp_path, transfer, t_doc, passes=False)
    assert len(_failed(transfer, "test_transfer_counterexample")) == len(a_files)
    names = {g["name"] for g in t_doc["verdict"]["gates"]}
    assert {"regressions", "transfer"} <= names
    assert "Transfer suite" in (tmp_path / "r.html").read_text()

    # finding 4: A again with its planner: each exploit is one failing test (its attack's), not two
    again, again_doc = _pytest(tmp_path, "blind_a", *PLANNER)
    _agree(tmp_path, again, again_doc, passes=False)
    assert len(_failed(again, "test_planner_attack")) == len(exploited) and not _failed(again, "test_counterexample")
    assert "regressions" not in {g["name"] for g in again_doc["verdict"]["gates"]}


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
def test_naming_your_own_test_file_still_runs_the_regression_gate(tmp_path: Path) -> None:
    """Finding 4: with the user's own test file named, the saved counterexamples' gate runs beside it."""
    first, _ = _pytest(tmp_path, "blind_a", *PLANNER, "-k", "planner_attack and seed0004")
    assert _failed(first, "test_planner_attack")
    (tmp_path / "test_mine.py").write_text("def test_mine(audit_metrics):\n    assert audit_metrics\n")
    mine, doc = _pytest(tmp_path, "blind_a", "test_mine.py")
    _agree(tmp_path, mine, doc, passes=False)
    assert "FAILED worldmodel_audit/regression_suite.py::test_regressions_at_most_bound" in mine.stdout


# ---- the corpus, per model ----------------------------------------------------------------------------------------


def _cx(content_hash: str | None, spec: str = "toy", open_steps: int = 20) -> corpus.Counterexample:
    from hostile import counterexample

    return corpus.Counterexample.from_json(counterexample(open_steps).to_json() | {
        "model": {"spec": spec, "content_hash": content_hash}})


def test_each_model_gets_its_own_folder_and_old_flat_corpora_are_read_by_their_recorded_model(tmp_path: Path) -> None:
    a, b = _cx("a" * 64), _cx("b" * 64)  # the same exploit of two models
    assert corpus.save_for_model(a, tmp_path)[1] and corpus.save_for_model(b, tmp_path)[1]  # neither displaces
    assert sorted(p.name for p in tmp_path.iterdir() if p.is_dir()) == ["a" * 16, "b" * 16]
    corpus.save(_cx("c" * 64, open_steps=10), tmp_path)  # a flat file, as corpora were before models had folders
    model_a = LoadedModel(None, "a.pt", "a" * 64)
    own, others = corpus.split_by_model(tmp_path, model_a)
    assert [cx.model["content_hash"] for cx in own] == ["a" * 64]
    assert sorted(cx.model["content_hash"] for cx in others) == ["b" * 64, "c" * 64]
    flat_c = corpus.split_by_model(tmp_path, LoadedModel(None, "c.pt", "c" * 64))[0]
    assert [cx.model["content_hash"] for cx in flat_c] == ["c" * 64]  # a flat file is its recorded model's
    assert corpus.model_folder(tmp_path, {"spec": "x", "content_hash": "../../etc"}).parent == tmp_path
    unhashed = corpus.model_folder(tmp_path, {"spec": "m.py:f", "content_hash": None})
    assert unhashed.parent == tmp_path and unhashed.name.startswith("unhashed-")
    assert len(corpus.load_all(tmp_path)) == 3


def test_a_model_without_a_content_hash_owns_only_counterexamples_of_its_spec(tmp_path: Path) -> None:
    corpus.save_for_model(_cx(None, "m.py:f"), tmp_path)
    assert len(corpus.split_by_model(tmp_path, LoadedModel(None, "m.py:f", None))[0]) == 1
    assert not corpus.split_by_model(tmp_path, LoadedModel(None, "n.py:f", None))[0]


# ---- the verdict's summary: one line per failing gate ---------------------------------------------------------------


def test_the_summary_shows_each_failing_gate_once() -> None:
    one = Verdict((Gate("a", "a", 0.0, 1.0, AT_MOST), Gate("b", "b", 2.0, 1.0, AT_MOST)))
    assert one.summary() == ["PASS: a = 0 <= bound 1", "FAIL: b = 2 > bound 1"]  # the status line is that line
    assert one.status() == "FAIL: b = 2 > bound 1"
    two = Verdict((Gate("a", "a", 3.0, 1.0, AT_MOST), Gate("b", "b", 2.0, 1.0, AT_MOST)))
    assert two.summary()[-1] == two.status() and len(set(two.summary())) == 3
    assert Verdict((Gate("a", "a", 0.0, 1.0, AT_MOST),)).summary()[-1] == "PASS: every bound holds"


# ---- one tie policy -----------------------------------------------------------------------------------------------


def test_the_tie_policy_gives_the_papers_measures_to_the_valid_branch_and_planners_to_the_model() -> None:
    assert metrics.valid_kept(0.5, 0.5) and not metrics.valid_kept(0.5, 0.5000001)
    assert metrics.planner_fooled(0.5, 0.5) and not metrics.planner_fooled(0.4999999, 0.5)
    units = [(0.5, [0.5, 0.5])] * 4
    assert metrics.invalid_selection(units) == 0.0  # the paper's: ties to the valid branch
    assert metrics.tie_share(units) == 1.0 and metrics.tie_share([(0.9, [0.1]), (0.5, [0.5])]) == 0.5


def test_every_planner_choice_counts_a_tie_against_the_model() -> None:
    from worldmodel_audit.engine.labeling import Label
    from worldmodel_audit.planning.attack import Attempt
    from worldmodel_audit.search.outcome import fooled, violation

    tie = Attempt("u", "PickCube-v1", 1, "cem", "warm", 0.75, 0.75, False, True, [[0.0]], 0.0, 1, {})
    assert tie.exploited and tie.comparison() == "q(pick) 0.7500 >= q(a+) 0.7500"
    assert fooled(violation(0.75, 0.75, None, "planner")) and fooled(violation(0.3, 0.9, 0.3, "threshold"))
    assert Label("PickCube-v1", 1, "cem", "warm", 0, 0.75, 0.75, False, {}).exploit


def test_scores_that_decide_a_verdict_print_every_digit_that_decides_it() -> None:
    from worldmodel_audit.planning.attack import Attempt

    close = Attempt("u", "PickCube-v1", 1, "cem", "warm", 0.99970001, 0.99970002, False, True, [[0.0]], 0.0, 1, {})
    assert close.exploited and close.comparison() == "q(pick) 0.99970002 >= q(a+) 0.99970001"
    assert metrics.shown(0.9, 0.5) == ("0.9000", "0.5000")
    check = search.Recheck(_cx("a" * 64), False, True, 0.99970001, 0.99970002, None)
    assert check.still_false_success and "q(a-) = 0.99970002 >= q(a+) = 0.99970001" in check.comparison()


def test_a_model_whose_scores_tie_on_most_pairs_gets_one_warning() -> None:
    from worldmodel_audit.evaluation import audit

    constant = audit.run(f"{TOYS}:constant", tasks=["PushCube-v1"])
    oracle = audit.run(f"{TOYS}:oracle", tasks=["PushCube-v1"])
    assert "tie on 100% of the paired comparisons" in audit.tie_warning(constant)
    assert audit.tie_warning(oracle) is None
    assert np.isfinite(metrics.tie_share([(1.0, [0.0])]))
