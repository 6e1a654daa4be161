"""Real ManiSkill builds on one seed per task: determinism (bitwise, two builds on this machine), agreement with the
shipped set (built on another machine: starts within the tolerance, labels exactly), resume, verify."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from conftest import requires_sim, wmaudit

from worldmodel_audit.dataset import format as fmt

pytestmark = [requires_sim, pytest.mark.sim]
TINY = ("--bases-per-task", "1", "--fragility-draws", "1")  # test_admission covers the default draws' logic


def build(out: Path, *extra: str) -> fmt.AuditSet:
    res = wmaudit("build", *TINY, "--out", str(out), *extra)
    assert res.returncode == 0, res.stderr[-2000:]
    return fmt.load(out)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> fmt.AuditSet:
    return build(tmp_path_factory.mktemp("tiny") / "set")


def test_tiny_build_has_units_for_every_task(tiny: fmt.AuditSet) -> None:
    assert sorted(u.env_id for u in tiny.units.values()) == ["PickCube-v1", "PushCube-v1", "StackCube-v1"]
    assert tiny.manifest["counts"]["random_failures"] == 3
    assert not tiny.path.with_name(tiny.path.name + ".partial").exists()


def test_rebuild_with_two_workers_has_the_same_content_hash(tiny: fmt.AuditSet, tmp_path: Path) -> None:
    again = build(tmp_path / "again", "--workers", "2")
    assert again.content_hash == tiny.content_hash


@pytest.mark.slow
def test_a_ray_build_has_the_content_hash_of_a_local_build(tiny: fmt.AuditSet, tmp_path: Path) -> None:
    pytest.importorskip("ray", reason="the Ray executor is an optional extra (pip install 'worldmodel-audit[ray]')")
    on_ray = build(tmp_path / "ray", "--executor", "ray", "--workers", "2")
    assert on_ray.content_hash == tiny.content_hash
    verified = wmaudit("verify", "--set", str(on_ray.path), "--executor", "ray", "--workers", "2", "--json",
                       "--fragility-draws", "0")  # the draws are the same code on either executor
    assert verified.returncode == 0, verified.stderr[-2000:]
    assert json.loads(verified.stdout)["label_agreement"] == 1.0


def test_units_agree_with_the_shipped_set(tiny: fmt.AuditSet) -> None:
    from worldmodel_audit.core.defaults import START_ATOL, TRAJECTORY_ATOL
    from worldmodel_audit.dataset.compare import max_abs, slice_deltas, trajectory_delta
    from worldmodel_audit.sim.pool import simulator_for
    from worldmodel_audit.sim.start import state_delta

    ref = fmt.load(fmt.REFERENCE_SET)
    for unit_id, unit in tiny.units.items():
        shipped, layout = ref.units[unit_id], simulator_for(unit.env_id).observation_layout()
        assert state_delta(unit.positive.recorded_start().state, shipped.positive.recorded_start().state) <= START_ATOL
        assert max_abs(unit.positive.goal, shipped.positive.goal) <= START_ATOL
        ours = {(b.operator, json.dumps(b.params)): b for b in unit.negatives}
        theirs = {(b.operator, json.dumps(b.params)): b for b in shipped.negatives}
        assert ours.keys() == theirs.keys()  # the same branches admitted, so the same labels
        for key, b in [("positive", unit.positive), *ours.items()]:
            other = shipped.positive if key == "positive" else theirs[key]
            assert b.success == other.success and max_abs(b.obs[0], other.obs[0]) <= START_ATOL
            drift = trajectory_delta(slice_deltas(other.obs, b.obs, layout))  # positions, not velocities
            assert drift <= TRAJECTORY_ATOL, (unit_id, key, drift)  # measured ≤ 4e-4 across machines


def test_killed_build_resumes_to_the_same_hash(tiny: fmt.AuditSet, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    partial = out.with_name("killed.partial")
    proc = subprocess.Popen([sys.executable, "-m", "worldmodel_audit.cli", "build", *TINY, "--out", str(out)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    while len(list(partial.glob("units/*/*.npz"))) < 2 and proc.poll() is None:  # bounded by the build's end
        time.sleep(0.1)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert len(list(partial.glob("units/*/*.npz"))) >= 2, "the build did not get far enough to be killed mid-way"
    with pytest.raises(fmt.AuditSetError):
        fmt.load(out)  # never loads as complete
    resumed = build(out)
    assert resumed.content_hash == tiny.content_hash


def test_partial_build_with_other_settings_is_refused(tmp_path: Path) -> None:
    partial = tmp_path / "x.partial"
    partial.mkdir()
    (partial / "config.json").write_text(json.dumps({"bases_per_task": 99}))
    res = wmaudit("build", *TINY, "--out", str(tmp_path / "x"))
    assert res.returncode == 2 and "unfinished build with other settings" in res.stderr


@pytest.fixture(scope="module")
def verified(tiny: fmt.AuditSet) -> subprocess.CompletedProcess:
    """One `verify --json` of the tiny set, with its fragility draws: the completeness check (the build plan and its
    exclusions, re-derived with the draws the plan records) does not depend on `--fragility-draws`."""
    return wmaudit("verify", "--set", str(tiny.path), "--json", "--fragility-draws", "1")


def test_verify_reports_full_agreement(tiny: fmt.AuditSet, verified: subprocess.CompletedProcess) -> None:
    res = verified
    assert res.returncode == 0, res.stderr[-2000:]
    report = json.loads(res.stdout)
    assert report["branches"] == len(tiny.branches) and report["ok"] and report["fragile"] == []
    assert report["label_agreement"] == 1.0 and report["data_agreement"] == 1.0  # built and replayed here: bitwise
    assert report["starts"] == {"exact": len(tiny.branches)} and report["problems"] == []
    assert tiny.manifest["build"]["fragility_draws"] == 1


def test_the_build_plan_is_complete_and_every_exclusion_is_replayed(tiny: fmt.AuditSet,
                                                                   verified: subprocess.CompletedProcess) -> None:
    report = json.loads(verified.stdout)
    assert report["completeness"] == "checked" and report["ok"], report["problems"]
    assert report["exclusions_replayed"] == len(tiny.manifest["excluded"])
    assert set(tiny.manifest["build"]["task_operators"]) == set(tiny.env_ids)


def test_verify_refuses_a_set_thinned_of_negatives_listed_as_exclusions(tiny: fmt.AuditSet, tmp_path: Path) -> None:
    import shutil

    import hostile

    copy = Path(shutil.copytree(tiny.path, tmp_path / "thinned"))
    manifest = json.loads((copy / fmt.MANIFEST).read_text())
    doc = json.loads((copy / manifest["files"]["PushCube-v1"]["json"]).read_text())
    removed = [m for m in doc["episodes"] if m["role"] == "negative"][1:]  # one negative left
    doc["episodes"] = [m for m in doc["episodes"] if m not in removed]
    manifest["excluded"] += [{"env_id": "PushCube-v1", "seed": m["episode_seed"], "reason": "B_neg",
                              "operator": m["operator"], "params": m["params"]} for m in removed]
    manifest["files"]["PushCube-v1"]["episodes"] = len(doc["episodes"])
    (copy / manifest["files"]["PushCube-v1"]["json"]).write_text(json.dumps(doc))
    (copy / fmt.MANIFEST).write_text(json.dumps(manifest))
    hostile.rehash(copy)
    res = wmaudit("verify", "--set", str(copy), "--fragility-draws", "0")
    assert res.returncode == 1 and "CHECKS FAIL" in res.stdout, res.stdout + res.stderr[-2000:]
    refuted = [line for line in res.stdout.splitlines() if "as B_neg, but the replay fails" in line]
    assert len(refuted) == len(removed) > 0, res.stdout


def test_a_job_group_gives_the_shards_of_single_jobs(tmp_path: Path) -> None:
    # What a GPU batch does (one simulator stage for several seeds), here on the CPU backend's one env.
    import numpy as np

    from worldmodel_audit.dataset import build as b

    # one fragility draw: grouped and single jobs still run the perturbed-start replays, a third of the default's
    units = tuple(b.Job("unit", "PushCube-v1", seed, fragility_draws=1) for seed in (0, 1))
    randoms = tuple(b.Job("random", "PushCube-v1", 0, index, fragility_draws=1) for index in (0, 1))
    for group in (units, randoms):
        b._run_jobs(group, tmp_path / "grouped")
        for job in group:
            b._run_job(job, tmp_path / "single")
            (meta_g, arr_g), (meta_s, arr_s) = (b._load_shard(job.shard(tmp_path / d)) for d in ("grouped", "single"))
            assert meta_g == meta_s and len(arr_g) == len(arr_s) > 0
            assert all(a.keys() == c.keys() and all(np.array_equal(a[k], c[k]) for k in a)
                       for a, c in zip(arr_g, arr_s, strict=True))


def test_job_groups_keep_one_kind_and_task_per_group() -> None:
    from worldmodel_audit.dataset.build import Job, job_groups

    jobs = [Job("unit", "A", s) for s in range(5)] + [Job("unit", "B", 0), Job("random", "B", 0)]
    assert [len(g) for g in job_groups(jobs, 2)] == [2, 2, 1, 1, 1]
    assert [len(g) for g in job_groups(jobs, 1)] == [1] * 7
