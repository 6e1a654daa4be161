"""`wmaudit search`, `shrink`, `replay COUNTEREXAMPLE.json` and `corpus merge`, as a user runs them."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import REPO, requires_sim, wmaudit

from worldmodel_audit import cli
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation import audit
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.models.spec import load_model
from worldmodel_audit.store import corpus

TOYS = Path(__file__).with_name("toy_models.py")
pytestmark = [requires_sim, pytest.mark.sim, pytest.mark.slow]


def test_search_shrink_replay_and_merge(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    root, report = tmp_path / "corpus", tmp_path / "found.json"
    out = wmaudit("search", "--world-model", f"{TOYS}:planted", "--task", "PickCube-v1", "--operator", "open-lift",
                  "--budget", "8", "--corpus", str(root), "--json", str(report))
    assert out.returncode == 1, out.stderr
    assert "PickCube-v1 open-lift:" in out.stdout and "verified false success(es) found" in out.stdout
    found = json.loads(report.read_text())["counterexamples"]
    (root,) = root.iterdir()  # the model's folder of the corpus
    saved = corpus.load(root)
    units = {cx["unit_id"] for cx in found}
    assert found and len(saved) == len(units) == len(list(root.glob("*.json")))  # one file per unit and operator
    for cx in saved:  # each the smallest found for its unit
        assert cx.params["open_steps"] == min(f["params"]["open_steps"] for f in found if f["unit_id"] == cx.unit_id)
    smallest = min(saved, key=lambda cx: cx.params["open_steps"])
    path = root / smallest.filename

    shrink = wmaudit("shrink", str(path), "--world-model", f"{TOYS}:planted", "--save")
    assert shrink.returncode == 0, shrink.stderr
    assert "minimal failing λ on the ray" in shrink.stdout and "bracket" in shrink.stdout
    assert shrink.stdout.count("replay {'open_steps'") >= 2
    boundary = corpus.read(path)
    if f"saved {path}" in shrink.stdout:  # the boundary λ is smaller, and still a false success of the model
        assert boundary.params["open_steps"] < smallest.params["open_steps"] and boundary.found_by.endswith("+shrink")
    else:
        assert "not saved" in shrink.stdout and boundary == smallest
    assert len(list(root.glob("*.json"))) == len(units)
    saved = corpus.load(root)

    replay = wmaudit("replay", str(path))
    assert replay.returncode == 0, replay.stderr
    assert "final success False (stored label False: agrees)" in replay.stdout
    rescored = wmaudit("replay", str(path), "--world-model", f"{TOYS}:planted")
    assert rescored.returncode == 0 and "still a false success" in rescored.stdout, rescored.stderr
    fixed = wmaudit("replay", str(path), "--world-model", f"{TOYS}:oracle")
    assert fixed.returncode == 0 and "no longer a false success" in fixed.stdout, fixed.stderr
    # usage errors, in-process: they stop before any simulator or model is loaded, so a process start is all they cost
    assert cli.main(["shrink", str(path), "--save"]) == 2 and "needs --world-model" in capsys.readouterr().err

    bad = tmp_path / "bad.json"
    bad.write_text("{")
    assert cli.main(["shrink", str(bad)]) == 2 and "corrupted or truncated" in capsys.readouterr().err

    # Merge into a copy of the reference set: new units in split `found`, every other split unchanged.
    base = tmp_path / "set"
    shutil.copytree(fmt.REFERENCE_SET, base)
    merged_dir = tmp_path / "merged"
    merge = wmaudit("corpus", "merge", str(root), "--set", str(base), "--out", str(merged_dir))
    assert merge.returncode == 0, merge.stderr
    merged = fmt.load(merged_dir)
    found_units = merged.select(split="found")
    assert {u.unit_id for u in found_units} == {f"{cx.unit_id}-found" for cx in saved}
    assert sum(len(u.negatives) for u in found_units) == len(corpus.distinct(saved))
    assert all(not b.success for u in found_units for b in u.negatives) and all(u.positive.success
                                                                                for u in found_units)
    original = fmt.load(base)
    oracle = load_model(f"{TOYS}:oracle")
    before = audit.evaluate(oracle, original, score_audit_set(oracle, original)).metrics
    after = audit.evaluate(oracle, merged, score_audit_set(oracle, merged)).metrics
    assert after["pfpr"] == before["pfpr"] and after["threshold"] == before["threshold"]
    planted = load_model(f"{TOYS}:planted")
    on_found = audit.evaluate(planted, merged, score_audit_set(planted, merged), split="found").metrics
    assert on_found["invalid_selection"] == 1.0
    by_key = {(cx.seed, cx.params["open_steps"]): cx for cx in saved}
    for b in (b for u in found_units for b in u.negatives):
        np.testing.assert_array_equal(b.actions, by_key[(b.seed, b.params["open_steps"])].actions_array())
    again = wmaudit("corpus", "merge", str(root), "--set", str(merged_dir))
    assert again.returncode == 0 and "added 0" in again.stdout

    # a model that ties every plan prefers the boundary λ too: --save replaces the file with the smaller one
    before = corpus.read(path)
    tie = wmaudit("shrink", str(path), "--world-model", f"{TOYS}:constant", "--save")
    assert tie.returncode == 0 and f"saved {path}" in tie.stdout, tie.stdout + tie.stderr
    kept = corpus.read(path)
    assert kept.size < before.size and kept.found_by.endswith("+shrink")
    assert kept.model["spec"] == f"{TOYS}:constant" and not kept.sim_success
    assert len(list(root.glob("*.json"))) == len(units)


def test_search_cases_spread_over_ray_find_what_a_local_run_finds(tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the Ray executor is an optional extra (pip install 'worldmodel-audit[ray]')")
    found = {}
    for name, extra in (("local", ()), ("ray", ("--executor", "ray", "--workers", "2"))):
        report = tmp_path / f"{name}.json"
        out = wmaudit("search", "--world-model", f"{TOYS}:planted", "--task", "PickCube-v1", "--budget", "4",
                      "--no-save", "--json", str(report), *extra)
        assert out.returncode == 1, out.stderr[-2000:]
        found[name] = sorted((cx["unit_id"], cx["operator"], json.dumps(cx["params"]))
                             for cx in json.loads(report.read_text())["counterexamples"])
    assert found["local"] and found["ray"] == found["local"]


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
def test_planner_counterexamples_replay_shrink_and_merge_from_the_cli(tmp_path: Path) -> None:
    toys = REPO / "tests" / "toy_models.py"
    cx_dir, report = tmp_path / "cx", tmp_path / "attack.json"
    res = wmaudit("attack", "--world-model", f"{toys}:planted", "--planner", f"{toys}:open_gripper", "--budget", "2",
                  "--tasks", "PickCube-v1", "--shrink", "--shrink-budget", "8", "--corpus", str(cx_dir), "--json",
                  str(report), "--no-cache")
    assert res.returncode == 1, res.stderr[-2000:]  # exploited
    doc = json.loads(report.read_text())
    assert doc["metrics"]["exploit_rate"]["value"] == 1.0 and doc["runs"][0]["planner"] == "open-gripper"
    saved = sorted(cx_dir.glob("*/*.json"))  # in the model's folder of the corpus
    assert len(saved) == 7
    replay = wmaudit("replay", str(saved[0]))
    assert replay.returncode == 0 and "agrees" in replay.stdout
    shrink = wmaudit("shrink", str(saved[0]), "--world-model", f"{toys}:planted", "--save")
    assert shrink.returncode == 0 and "changed steps" in shrink.stdout, shrink.stderr
    assert f"saved {saved[0]}" in shrink.stdout or "not saved" in shrink.stdout
    assert len(list(cx_dir.glob("*/*.json"))) == 7  # replaced in place, or kept
    merged = tmp_path / "merged"
    merge = wmaudit("corpus", "merge", str(cx_dir), "--set", "reference", "--out", str(merged))
    assert merge.returncode == 0, merge.stderr[-2000:]
    found = [b for b in fmt.load(merged).branches if b.split == "found" and b.role == "negative"]
    assert len(found) == 7 and {b.family for b in found} == {"planner"}
    again = wmaudit("corpus", "merge", str(cx_dir), "--set", str(merged))
    assert again.returncode == 0 and "added 0" in again.stdout
