"""The shipped reference audit set: Table II counts, families, split integrity, paired structure."""

from __future__ import annotations

import json
import shutil
from collections import Counter

import pytest
from conftest import wmaudit

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.interventions import FAMILIES


@pytest.fixture(scope="module")
def ref() -> fmt.AuditSet:
    return fmt.load(fmt.REFERENCE_SET)


def test_the_package_knows_its_shipped_sets_content_hash(ref: fmt.AuditSet, tmp_path) -> None:
    """`REFERENCE_CONTENT_HASH` names the shipped entries, so loading them skips only their schema checks; an edited
    copy has another hash and is checked (its malformed entry refused)."""
    from worldmodel_audit.dataset.paths import REFERENCE_CONTENT_HASH

    assert ref.content_hash == REFERENCE_CONTENT_HASH
    copy = tmp_path / "set"
    shutil.copytree(fmt.REFERENCE_SET, copy)
    entry = ref.manifest["files"]["PushCube-v1"]["json"]
    doc = json.loads((copy / entry).read_text())
    doc["episodes"][0]["success"] = "yes"
    (copy / entry).write_text(json.dumps(doc))
    manifest = json.loads((copy / "manifest.json").read_text())
    episodes = {env_id: json.loads((copy / e["json"]).read_text())["episodes"]
                for env_id, e in manifest["files"].items()}
    manifest["content_hash"] = fmt.content_hash(manifest, episodes)
    (copy / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(fmt.AuditSetError, match="malformed at"):
        fmt.load(copy, verify=False, stamp_cache=None)


def test_table_ii_counts(ref: fmt.AuditSet) -> None:
    counts = ref.manifest["counts"]
    assert counts["bases"] == 150 and counts["random_failures"] == 150
    assert counts["negatives"] >= 700
    assert ref.manifest["splits"] == {"train": 105, "val": 24, "test": 21}
    for env_id in ("PickCube-v1", "StackCube-v1", "PushCube-v1"):
        assert ref.manifest["per_task"][env_id]["bases"] == 50
    assert len(ref.units) == 150 and len(ref.random_failures) == 150


def test_all_seven_families_have_test_negatives(ref: fmt.AuditSet) -> None:
    test_families = Counter(b.family for u in ref.select(split="test") for b in u.negatives)
    assert set(test_families) == set(FAMILIES)
    assert set(ref.manifest["per_family"]) == set(FAMILIES)


def test_units_are_paired_and_never_cross_splits(ref: fmt.AuditSet) -> None:
    starts: dict[str, str] = {}
    for unit in ref.units.values():
        assert unit.positive.success and unit.negatives
        for b in unit.negatives:
            assert not b.success
            assert b.split == unit.split
            assert b.init_state_sha256 == unit.positive.init_state_sha256
            assert b.meta["goal"] == unit.positive.meta["goal"]
        assert starts.setdefault(unit.positive.init_state_sha256, unit.split) == unit.split


def test_random_failures_are_train_only_and_failing(ref: fmt.AuditSet) -> None:
    assert all(b.split == "train" and not b.success for b in ref.random_failures)
    assert all(ref.units[b.unit_id].split == "train" for b in ref.random_failures)


def test_exclusions_are_counted_by_reason(ref: fmt.AuditSet) -> None:
    excluded = ref.manifest["excluded"]
    assert Counter(x["reason"] for x in excluded) == Counter(ref.manifest["exclusions"])


def test_size_budget() -> None:
    size = sum(p.stat().st_size for p in fmt.REFERENCE_SET.iterdir())
    assert size <= 25 * 2**20, f"reference set is {size / 2**20:.1f} MiB"


def test_show_json(ref: fmt.AuditSet) -> None:
    res = wmaudit("show", "--json")
    assert res.returncode == 0, res.stderr
    out = json.loads(res.stdout)
    assert out["content_hash"] == ref.content_hash
    assert out["counts"] == ref.manifest["counts"]
    assert set(out) >= {"path", "content_hash", "counts", "per_task", "per_family", "splits", "exclusions"}


def test_show_text() -> None:
    res = wmaudit("show")
    assert res.returncode == 0
    assert "Valid bases" in res.stdout and "105/24/21" in res.stdout
