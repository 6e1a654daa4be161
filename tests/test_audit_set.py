"""The on-disk format: round trip, content hash semantics, and clear errors for bad files."""

from __future__ import annotations

import contextlib
import json
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from conftest import synthetic_set

from worldmodel_audit.core.errors import AuditSetError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import writing


@contextlib.contextmanager
def _edited_json(path: Path) -> Iterator[Any]:
    """A set file's JSON document to edit in the block, written back after it."""
    doc = json.loads(path.read_text())
    yield doc
    path.write_text(json.dumps(doc))


def test_round_trip(fake_set: Path) -> None:
    aset = fmt.load(fake_set)
    assert len(aset.units) == 3 and len(aset.branches) == 9
    unit = aset.units["Fake-v1-seed0001"]
    assert unit.split == "val" and unit.positive.success and len(unit.negatives) == 2
    assert all(not b.success for b in unit.negatives)
    np.testing.assert_array_equal(unit.positive.obs[0], np.arange(3, dtype=np.float32) + 1)
    assert unit.positive.predicates["is_grasped"].dtype == bool
    assert [u.unit_id for u in aset.select(split="test")] == ["Fake-v1-seed0002"]


def test_content_hash_ignores_file_bytes_and_compression(tmp_path: Path, monkeypatch) -> None:
    a = fmt.load(synthetic_set(tmp_path / "a")).content_hash
    monkeypatch.setattr(writing, "_COMPRESSION", {"compression": "lzf"})
    monkeypatch.setattr(writing, "_MIN_COMPRESSED_BYTES", 0)
    b_path = synthetic_set(tmp_path / "b")
    assert (tmp_path / "a" / "Fake-v1.h5").read_bytes() != (b_path / "Fake-v1.h5").read_bytes()
    assert fmt.load(b_path).content_hash == a


def test_content_hash_ignores_versions_but_not_labels(tmp_path: Path) -> None:
    path = synthetic_set(tmp_path / "a")
    base = fmt.load(path)
    manifest = json.loads((path / "manifest.json").read_text())
    episodes = {"Fake-v1": json.loads((path / "Fake-v1.json").read_text())["episodes"]}
    assert fmt.content_hash({**manifest, "versions": {"x": "9"}}, episodes) == base.content_hash
    episodes["Fake-v1"][1]["success"] = True
    assert fmt.content_hash(manifest, episodes) != base.content_hash


def test_missing_directory(tmp_path: Path) -> None:
    with pytest.raises(AuditSetError, match="not a directory"):
        fmt.load(tmp_path / "nope")


def test_incomplete_set_without_manifest_does_not_load(fake_set: Path) -> None:
    (fake_set / "manifest.json").unlink()
    with pytest.raises(AuditSetError, match=r"manifest\.json: file is missing"):
        fmt.load(fake_set)


@pytest.mark.parametrize("name", ["manifest.json", "Fake-v1.json"])
def test_truncated_json(fake_set: Path, name: str) -> None:
    path = fake_set / name
    path.write_bytes(path.read_bytes()[: len(path.read_bytes()) // 2])
    with pytest.raises(AuditSetError, match=rf"{name}: not valid JSON"):
        fmt.load(fake_set)


def test_truncated_h5(fake_set: Path) -> None:
    path = fake_set / "Fake-v1.h5"
    path.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(AuditSetError, match=r"Fake-v1\.h5: cannot read HDF5"):
        fmt.load(fake_set)


def test_missing_h5(fake_set: Path) -> None:
    (fake_set / "Fake-v1.h5").unlink()
    with pytest.raises(AuditSetError, match=r"Fake-v1\.h5: file is missing"):
        fmt.load(fake_set)


def test_corrupted_trajectory_data_is_named(fake_set: Path) -> None:
    with h5py.File(fake_set / "Fake-v1.h5", "r+") as f:
        f["traj_4/actions"][0, 0] = 0.75
    with pytest.raises(AuditSetError, match=r"traj_4 does not match its data hash"):
        fmt.load(fake_set)


def test_missing_trajectory(fake_set: Path) -> None:
    with h5py.File(fake_set / "Fake-v1.h5", "r+") as f:
        del f["traj_8"]
    with pytest.raises(AuditSetError, match="traj_8 is missing"):
        fmt.load(fake_set)


def test_edited_episode_entry_breaks_the_content_hash(fake_set: Path) -> None:
    with _edited_json(fake_set / "Fake-v1.json") as doc:
        doc["episodes"][1]["success"] = True  # relabel a negative
    with pytest.raises(AuditSetError, match="content hash mismatch"):
        fmt.load(fake_set)


def test_dropped_episode_is_a_count_mismatch(fake_set: Path) -> None:
    with _edited_json(fake_set / "Fake-v1.json") as doc:
        doc["episodes"].pop()
    with pytest.raises(AuditSetError, match="8 episodes, the manifest says 9"):
        fmt.load(fake_set)


def test_wrong_schema(fake_set: Path) -> None:
    with _edited_json(fake_set / "manifest.json") as m:
        m["schema"] = 999
    with pytest.raises(AuditSetError, match="schema 999"):
        fmt.load(fake_set)


def test_a_unit_crossing_splits_is_refused(tmp_path: Path, monkeypatch) -> None:
    real_write = writing.write

    def cross(out, manifest, tasks):  # a negative of a train unit labelled test, with valid hashes
        doc, items = tasks["Fake-v1"]
        items[1] = ({**items[1][0], "split": "test"}, items[1][1])
        return real_write(out, manifest, {"Fake-v1": (doc, items)})

    monkeypatch.setattr(writing, "write", cross)
    path = synthetic_set(tmp_path / "s")
    with pytest.raises(AuditSetError, match="crosses splits"):
        fmt.load(path)


def test_verify_takes_a_mined_sets_split_layout_and_still_refuses_a_built_sets(tmp_path: Path) -> None:
    """A set `wmaudit mine` wrote holds only split `mined`, from fresh seeds: no split problem. Mined units without
    a train unit of their seed in a built set, and a train unit in a mined set, still are."""
    from worldmodel_audit.dataset.verify import split_problems, split_rule

    mining = {"first_seed": 100000}
    mined = fmt.load(synthetic_set(tmp_path / "mined", splits=("mined",), mining=mining))
    assert split_problems(mined) == [] and split_rule(mined) == "mined"
    built = fmt.load(synthetic_set(tmp_path / "built", splits=("train", "mined", "mined")))
    assert split_rule(built) == "not recorded"
    assert [p["unit_id"] for p in split_problems(built)] == ["Fake-v1-seed0001", "Fake-v1-seed0002"]
    edited = fmt.load(synthetic_set(tmp_path / "edited", splits=("mined", "train"), mining=mining))
    assert [p["detail"] for p in split_problems(edited)] == [
        "split: a train unit in a mined set (its units are all of split mined)"]


def test_lazy_load_reads_the_rest_on_first_use(fake_set: Path) -> None:
    lazy, full = fmt.load(fake_set, verify=False), fmt.load(fake_set)
    a, b = lazy.units["Fake-v1-seed0002"].negatives[1], full.units["Fake-v1-seed0002"].negatives[1]
    assert set(a.loaded) == {"actions", "obs"}
    assert fmt.data_sha256(a.arrays) == fmt.data_sha256(b.arrays) == a.data_sha256
    np.testing.assert_array_equal(a.predicates["is_grasped"], b.predicates["is_grasped"])


def test_lazy_load_still_checks_the_content_hash(fake_set: Path) -> None:
    with _edited_json(fake_set / "Fake-v1.json") as doc:
        doc["episodes"][2]["operator"] = "renamed"
    with pytest.raises(AuditSetError, match="content hash mismatch"):
        fmt.load(fake_set, verify=False)


def test_rewrite_replaces_atomically_and_leaves_no_temp_dirs(tmp_path: Path) -> None:
    out = synthetic_set(tmp_path / "s", units=2)
    first = fmt.load(out).content_hash
    synthetic_set(tmp_path / "s", units=3)
    assert fmt.load(out).content_hash != first
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_failed_write_keeps_the_old_set(tmp_path: Path) -> None:
    out = synthetic_set(tmp_path / "s", units=2)
    before = fmt.load(out).content_hash
    doc = writing.trajectory_json("Fake-v1", {}, 5, [])
    bad = {"Fake-v1": (doc, [({"episode_id": 0}, {"x": np.array([object()])})])}
    with pytest.raises(TypeError):
        writing.write(out, {"counts": {}}, bad)
    assert fmt.load(out).content_hash == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]
    shutil.rmtree(out)
