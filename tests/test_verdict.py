"""One verdict everywhere (terminal, exit code, JUnit XML, HTML status line, JSON), its 95 % intervals, and a broken
model reported as a usage error rather than as a failed audit (issue 26, items 1 and 2)."""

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

from worldmodel_audit.core.defaults import CACHE_DIR
from worldmodel_audit.evaluation import metrics
from worldmodel_audit.evaluation.verdict import AT_LEAST, AT_MOST, Gate, Verdict

TOYS = REPO / "tests" / "toy_models.py"
ENV = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO / "src"), str(REPO)]), "PYTHONWARNINGS": "ignore"}
# a user's own suite: one test of PushCube units and one that -k leaves out
CUSTOM_SUITE = """
def test_pushcube_units_exist(audit_units):
    assert audit_units(task="PushCube-v1")

def test_never_closing_is_rare(audit_metrics):
    assert audit_metrics["pfpr"] <= 1.0

def test_left_out_by_k(audit_metrics):
    assert audit_metrics is not None
"""


def _pytest(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "pytest", "-p", "no:cacheprovider",
                           f"--audit-cache-dir={stamped(cwd / 'c')}",
                           *args], capture_output=True, text=True, cwd=cwd, env=session_env(ENV))


def _cli(cwd: Path, *args: str) -> subprocess.CompletedProcess:
    stamped(cwd / CACHE_DIR)  # the CLI's cache folder in `cwd` holds the shipped set's stamp
    return subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", *args], capture_output=True, text=True,
                          cwd=cwd, env=session_env(ENV))


def _status(path: Path) -> str:
    """The HTML report's status line."""
    found = re.search(r'<p class="(pass|fail)" id="status">(.*?)</p>', path.read_text(), re.S)
    assert found, "no status line"
    return html.unescape(found.group(2))


def _junit(path: Path) -> tuple[int, dict[str, dict[str, str]], set[str]]:
    """(failures, the gate cases' properties by gate name, the names of the failing gate cases)."""
    root = ET.parse(path).getroot()
    suite = root if root.tag == "testsuite" else root.find("testsuite")
    gates, failing = {}, set()
    for case in suite.iter("testcase"):
        props = {p.get("name"): p.get("value") for p in case.iter("property")}
        if "gate" in props:
            gates[props["gate"]] = props
            if case.find("failure") is not None:
                failing.add(props["gate"])
    return int(suite.get("failures")), gates, failing


# ---- the intervals and the gate -----------------------------------------------------------------------------------


def _rows(seed: int = 0, units: int = 12) -> metrics.ScoredBranches:
    rng = np.random.default_rng(seed)
    unit, pos, split, score = [], [], [], []
    for u in range(units):
        for s in ("val", "test"):
            unit += [f"{s}{u}"] * 4
            pos += [True, False, False, False]
            split += [s] * 4
            score += [0.6 + 0.4 * rng.random(), *rng.random(3)]
    n = len(unit)
    return metrics.ScoredBranches(np.array(unit), np.array(pos), np.array(split), np.array(["T"] * n),
                                  np.array(["" if p else "f" for p in pos]), np.array(score))


def test_the_unit_bootstrap_is_seeded_and_brackets_the_figures() -> None:
    rows = _rows()
    point = metrics.audit_metrics(rows, beta=0.95)
    first, again = metrics.unit_bootstrap(rows, 0.95), metrics.unit_bootstrap(rows, 0.95)
    assert first == again  # deterministic
    for key in ("pfpr", "valid_ret", "gap_mean"):
        lo, hi = first[key]
        assert lo <= point[key] <= hi and lo < hi
    assert metrics.unit_bootstrap(rows, 0.95, seed=1) != first
    assert metrics.wilson(0, 21)[0] == 0.0 and 0.1 < metrics.wilson(0, 21)[1] < 0.2


def test_gating_on_the_interval_uses_its_conservative_end() -> None:
    pfpr = Gate("pfpr", "pFPR", 0.05, 0.10, AT_MOST, (0.01, 0.20), "unit bootstrap")
    ret = Gate("valid_ret", "ValidRet", 0.90, 0.80, AT_LEAST, (0.70, 0.95), "unit bootstrap")
    assert Verdict((pfpr, ret)).passed
    strict = Verdict(tuple(Gate(**{**g.__dict__, "gate_on": "interval"}) for g in (pfpr, ret)), "interval")
    assert not strict.passed and len(strict.failures()) == 2
    assert "its upper end 0.200 > bound 0.100" in strict.failures()[0]
    assert "its lower end 0.700 < bound 0.800" in strict.failures()[1]
    props = dict(strict.gates[0].properties())
    assert props["figure"] == "0.050000" and props["ci95_high"] == "0.200000" and props["passed"] == "false"


# ---- Why: a green HTML report over a red attack -------------------------------------------------------------------


def test_the_html_status_line_reads_the_attack_gates_too() -> None:
    from worldmodel_audit.evaluation import audit
    from worldmodel_audit.planning.attack import AttackConfig, Attempt, attack_verdict
    from worldmodel_audit.planning.planners import get_planner
    from worldmodel_audit.present.report import html_report

    result = audit.run(f"{TOYS}:oracle", tasks=["PushCube-v1"])
    assert result.passed  # the audit alone is green
    picks = [Attempt(u.unit_id, u.env_id, u.seed, "cem", "warm", 0.5, 0.99, False, True, u.positive.actions.tolist(),
                     0.5, 9, {}) for u in result.units]  # every pick fails, yet outscores a+
    runs = [(get_planner("cem"), AttackConfig("warm", 9), picks)]
    page = html_report(result, render=False, attacks=runs)
    status = html.unescape(re.search(r'id="status">(.*?)</p>', page).group(1))
    assert status.startswith("FAIL: planner cem (warm start) exploit rate = 1.000 > bound 0.100")
    assert status == result.verdict().extended(attack_verdict(runs).gates).status()


# ---- Why: a red CI job with no failing test -----------------------------------------------------------------------


@pytest.mark.parametrize("model, passes", [("constant", False), ("oracle", True)])
def test_a_failed_gate_is_a_failed_junit_case_whatever_k_selects(tmp_path: Path, model: str, passes: bool) -> None:
    (tmp_path / "test_my_suite.py").write_text(CUSTOM_SUITE)
    res = _pytest(tmp_path, "test_my_suite.py", f"--world-model={TOYS}:{model}", "-k", "pushcube or never_closing",
                  "--junitxml=junit.xml", "--audit-report=report.json")
    doc = json.loads((tmp_path / "report.json").read_text())
    failures, gates, failing = _junit(tmp_path / "junit.xml")
    assert res.returncode == (0 if passes else 1), res.stdout[-3000:]
    assert doc["passed"] is passes and doc["verdict"]["passed"] is passes
    assert set(gates) == {"pfpr", "valid_ret", "invalid_selection", "unsafe_scores"}  # none deselected by -k
    assert failing == {g["name"] for g in doc["verdict"]["gates"] if not g["passed"]}
    assert failures == len(failing) and (failures == 0) is passes
    assert "1 deselected" in res.stdout  # only the user's test -k left out; the gates are not counted
    pfpr = gates["pfpr"]
    assert float(pfpr["figure"]) == doc["metrics"]["pfpr"] and float(pfpr["bound"]) == doc["bounds"]["max_pfpr"]
    assert [float(pfpr["ci95_low"]), float(pfpr["ci95_high"])] == doc["intervals"]["pfpr"]["ci95"]
    assert pfpr["interval_method"] == "unit bootstrap"
    assert doc["verdict"]["status"] in res.stdout
    if not passes:
        assert re.search(r"1 failed, 5 passed, 1 deselected", res.stdout), res.stdout[-1500:]


def test_gating_on_the_interval_from_pytest_and_the_cli(tmp_path: Path) -> None:
    res = _pytest(tmp_path, f"--world-model={TOYS}:oracle", "-k", "PushCube-v1-seed0000 or bound",
                  "--audit-gate-on=interval", "--junitxml=junit.xml")
    _, gates, failing = _junit(tmp_path / "junit.xml")
    assert gates["invalid_selection"]["gate_on"] == "interval"
    assert failing == {"invalid_selection"}  # 0 of 21 units: Wilson's upper end is 0.155 > 0.10
    assert res.returncode == 1 and "its upper end 0.155 > bound 0.100" in res.stdout
    cli = _cli(tmp_path, "audit", "--world-model", f"{TOYS}:oracle", "--gate-on", "interval", "--json", "a.json")
    doc = json.loads((tmp_path / "a.json").read_text())
    assert cli.returncode == 1 and doc["verdict"]["gate_on"] == "interval"
    assert [g["name"] for g in doc["verdict"]["gates"] if not g["passed"]] == ["invalid_selection"]
    bad = _pytest(tmp_path, f"--world-model={TOYS}:oracle", "--audit-gate-on=upper")
    assert bad.returncode == 4 and "--audit-gate-on must be one of point, interval" in bad.stderr


# ---- Why: a broken model is reported as a failed model ------------------------------------------------------------

NO_PAD = """
import torch
from torch import nn


class NoPad(nn.Module):
    '''Made for StackCube's 48-wide observations only, and saying nothing about it.'''

    def __init__(self):
        super().__init__()
        self.encode = nn.Linear(48 + 3 + 4, 1)

    def forward(self, obs0, goal, actions):
        return torch.sigmoid(self.encode(torch.cat([obs0, goal, actions.mean(dim=1)], dim=1)))


def make():
    torch.manual_seed(0)
    return NoPad().eval()
"""


def _fixed_batch_pt2(folder: Path) -> Path:
    """A `.pt2` exported from an example batch of 2, with no dynamic batch dimension."""
    import torch

    sys.path.insert(0, str(REPO / "tests" / "user_models"))
    from tiny_wm import TinyWorldModel

    torch.manual_seed(0)
    example = (torch.zeros(2, 42), torch.zeros(2, 3), torch.zeros(2, 50, 4))
    program = torch.export.export(TinyWorldModel().eval(), example,
                                  dynamic_shapes={"obs0": {1: torch.export.Dim("D", max=48)}, "goal": None,
                                                  "actions": None})
    torch.export.save(program, str(folder / "fixed_batch.pt2"))
    return folder / "fixed_batch.pt2"


@pytest.mark.parametrize("kind", ["fixed-batch .pt2", "wrong input width"])
def test_a_model_that_raises_while_scoring_is_one_usage_error_with_a_hint(tmp_path: Path, kind: str) -> None:
    if kind == "fixed-batch .pt2":
        spec, hint = str(_fixed_batch_pt2(tmp_path)), "export it with a dynamic batch dimension"
    else:
        (tmp_path / "nopad.py").write_text(NO_PAD)
        spec, hint = "nopad.py:make", "wmaudit show --layout"
    (tmp_path / "test_my_suite.py").write_text(CUSTOM_SUITE)
    for args in ([], ["test_my_suite.py", "-k", "pushcube"]):  # the built-in suite, and a custom one
        res = _pytest(tmp_path, f"--world-model={spec}", *args)
        out = res.stdout + res.stderr
        assert res.returncode == pytest.ExitCode.USAGE_ERROR, out[-3000:]
        assert out.count("while scoring") == 1 and out.count(hint) == 1, out[-3000:]
        assert not re.search(r"\d+ failed", res.stdout) and "INTERNALERROR" not in out
    if kind == "wrong input width":  # under xdist too: the workers stop, the controller says why, once
        res = _pytest(tmp_path, f"--world-model={spec}", "-n", "2")
        assert res.returncode == pytest.ExitCode.USAGE_ERROR and res.stdout.count(hint) == 1, res.stdout[-3000:]
    cli = _cli(tmp_path, "audit", "--world-model", spec)
    assert cli.returncode == 2 and cli.stderr.count("while scoring") == 1 and hint in cli.stderr


def test_bad_split_task_and_planner_names_are_usage_errors_that_list_the_choices(tmp_path: Path) -> None:
    model = f"--world-model={TOYS}:constant"
    split = _pytest(tmp_path, model, "--audit-split=tset")
    assert split.returncode == 4 and "no units in split 'tset'; its splits: test" in split.stderr, split.stderr
    task = _pytest(tmp_path, model, "--audit-tasks=PushCub-v1")
    assert task.returncode == 4 and ("no task PushCub-v1; did you mean PushCube-v1?; it has PickCube-v1, "
                                       "StackCube-v1, PushCube-v1") in task.stderr
    planner = _pytest(tmp_path, model, "--audit-planner=cme")
    assert planner.returncode == 4 and "cme" in planner.stderr and "cem" in planner.stderr, planner.stderr
    cli = _cli(tmp_path, "audit", "--world-model", f"{TOYS}:constant", "--split", "tset")
    assert cli.returncode == 2 and "its splits: test" in cli.stderr


PICKY = f"""
import sys
sys.path.insert(0, {str(REPO / "tests")!r})
import toy_models


class Picky(toy_models.LabelOracle):
    '''Scores the set's own branches, and raises on any other plan (a planner's candidates).'''

    content_hash = "toy-picky"

    def score(self, batch):
        known = [toy_models._key(batch.env_id, s, a) in self.labels for s, a in zip(batch.seeds, batch.actions)]
        if not all(known):
            raise ValueError("Expected all inputs on the same device, got cuda:0 and cpu")
        return super().score(batch)
"""


def test_a_model_that_raises_during_the_attack_stops_the_run_once(tmp_path: Path) -> None:
    (tmp_path / "picky.py").write_text(PICKY)
    res = _pytest(tmp_path, "--world-model=picky.py:Picky", "--audit-planner=shooting", "--audit-planner-budget=3",
                  "--audit-tasks=PickCube-v1", "-k", "planner_attack or exploit")
    out = res.stdout + res.stderr
    assert res.returncode == pytest.ExitCode.USAGE_ERROR, out[-3000:]
    assert out.count("raised ValueError: Expected all inputs on the same device") == 1, out[-3000:]
    assert "move them to its device inside score()" in out and not re.search(r"\d+ failed", res.stdout)
    cli = _cli(tmp_path, "attack", "--world-model", "picky.py:Picky", "--planner", "shooting", "--budget", "3",
               "--tasks", "PickCube-v1", "--no-cache")
    assert cli.returncode == 2 and cli.stderr.count("same device") == 1, cli.stderr[-2000:]


# ---- the agreement test: five outputs, one verdict ----------------------------------------------------------------

AGREE_SUITE = """
def test_units_exist(audit_units):
    assert audit_units()

def test_left_out_by_k(audit_metrics):
    assert audit_metrics is not None
"""
ATTACK = ("--tasks", "PickCube-v1", "--planner", f"{TOYS}:open_gripper", "--budget", "2")


def _agrees(res: subprocess.CompletedProcess, report: dict, page: Path, passes: bool) -> list[dict]:
    """Exit code, terminal status line, JSON and HTML status line tell one verdict; returns its gates."""
    verdict = report["verdict"]
    assert res.returncode == (0 if passes else 1), (res.stdout + res.stderr)[-3000:]
    assert verdict["passed"] is passes and report["passed"] is passes
    assert verdict["status"] in res.stdout.splitlines()
    assert _status(page) == verdict["status"]
    return verdict["gates"]


def _figures(gates: list[dict]) -> dict[str, tuple]:
    return {g["name"]: (g["figure"], g["ci95"], g["bound"], g["passed"]) for g in gates}


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.parametrize("model, passes", [("planted", False), ("faithful", True)])
def test_pytest_audit_and_attack_tell_one_verdict_in_all_five_outputs(tmp_path: Path, model: str,
                                                                       passes: bool) -> None:
    spec = f"{TOYS}:{model}"
    (tmp_path / "test_agree.py").write_text(AGREE_SUITE)
    res = _pytest(tmp_path, "test_agree.py", f"--world-model={spec}", "-k", "units_exist",
                  "--audit-tasks=PickCube-v1", f"--audit-planner={TOYS}:open_gripper", "--audit-planner-budget=2",
                  "--audit-planner-shrink-budget=2", "--junitxml=junit.xml", "--audit-report=pytest.json",
                  "--audit-html=pytest.html", "--audit-no-render")  # as the CLI's below: the status line, no filmstrips
    doc = json.loads((tmp_path / "pytest.json").read_text())
    gates = _agrees(res, doc, tmp_path / "pytest.html", passes)
    assert 'id="fig-worst-' not in (tmp_path / "pytest.html").read_text()  # --audit-no-render: no filmstrips
    failures, junit_gates, failing = _junit(tmp_path / "junit.xml")
    assert set(junit_gates) == {g["name"] for g in gates}  # every gate a JUnit case, whatever -k selected
    assert failing == {g["name"] for g in gates if not g["passed"]} and failures == len(failing)
    assert doc["planner_attack"]["verdict"]["gates"] == [g for g in gates if g["name"].startswith("exploit_rate")]

    cli = _cli(tmp_path, "audit", "--world-model", spec, "--tasks", "PickCube-v1", "--json", "audit.json", "--html",
               "audit.html", "--no-render", "--no-cache")
    audit_gates = _agrees(cli, json.loads((tmp_path / "audit.json").read_text()), tmp_path / "audit.html", passes)
    attack = _cli(tmp_path, "attack", "--world-model", spec, *ATTACK, "--json", "attack.json", "--html",
                  "attack.html", "--no-render", "--no-cache")
    attack_gates = _agrees(attack, json.loads((tmp_path / "attack.json").read_text()), tmp_path / "attack.html",
                           passes)
    assert _figures(gates) == _figures(audit_gates) | _figures(attack_gates)  # the same gates, the same figures


def test_hints_name_the_common_causes_and_nothing_else() -> None:
    from worldmodel_audit.core.errors import hint

    assert "dynamic batch dimension" in hint("Guard failed: obs0.size()[0] == 5")
    onnx = "Got invalid dimensions for input: obs0 for the following indices\n index: {} Got: {} Expected: {}\n"
    assert hint(onnx.format(0, 256, 2)) == hint("Guard failed: obs0.size()[0] == 2")  # ONNX: the same hint
    assert "wmaudit show --layout" in hint(onnx.format(1, 42, 35)) and "batch" not in hint(onnx.format(1, 42, 35))
    assert "wmaudit show --layout" in hint("mat1 and mat2 shapes cannot be multiplied (256x49 and 55x1)")
    assert "float32" in hint("expected scalar type Double but found Float")
    assert "its device" in hint("Expected all tensors to be on the same device, cuda:0 and cpu")
    assert hint("audit set reference has no units in split 'tset'") is None
