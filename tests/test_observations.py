"""Camera observations at s0: present and hashed in the shipped set, read only for image models, identical on
re-render, refused clearly when damaged, and outside the content hash (a set without them is unchanged)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
from conftest import requires_sim, wmaudit

from worldmodel_audit.core.errors import AuditError, AuditSetError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import observations as obs
from worldmodel_audit.dataset import writing
from worldmodel_audit.dataset.add_observations import add_observations
from worldmodel_audit.dataset.extend import extend
from worldmodel_audit.dataset.summary import summarize
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.models.scoring import score_audit_set, score_branches
from worldmodel_audit.planning.attack import AttackConfig, attack
from worldmodel_audit.planning.planners import get_planner
from worldmodel_audit.sim.rollout import Rollout

SHIPPED_HASH = "19dd35d7688b3a116740b3faff501264a13baabb83d3928e6f7df9cd9f962d98"  # before images were added


@pytest.fixture(scope="module")
def ref() -> fmt.AuditSet:
    return fmt.load(fmt.REFERENCE_SET)


class Recorder:
    """A model that keeps every batch it scores; `observes` as given."""

    content_hash = None

    def __init__(self, observes: tuple[str, ...] = ()):
        self.observes, self.seen = observes, []

    def score(self, batch: Batch) -> np.ndarray:
        self.seen.append(batch)
        return np.full(len(batch), 0.5)


def subset(aset: fmt.AuditSet, unit_ids: set[str], out: Path, images: bool = True) -> fmt.AuditSet:
    """A small set of `unit_ids` of `aset` (its image files copied along when `images`)."""
    tasks = {}
    for env_id in aset.env_ids:
        items = [(dict(b.meta), b.arrays) for b in aset.branches if b.env_id == env_id and b.unit_id in unit_ids]
        if items:
            doc = json.loads((aset.path / aset.manifest["files"][env_id]["json"]).read_text())
            doc.pop("episodes")
            tasks[env_id] = (doc, [({**m, "episode_id": i}, a) for i, (m, a) in enumerate(items)])
    manifest = {k: v for k, v in aset.manifest.items() if k not in ("files", "content_hash", "schema")}
    manifest.update(summarize([m for _, items in tasks.values() for m, _ in items], []))
    return fmt.load(writing.write(out, manifest, tasks, observations_from=aset.path if images else None))


def copy_set(aset: fmt.AuditSet, out: Path) -> Path:
    shutil.copytree(aset.path, out)
    return out


def test_the_shipped_set_carries_hashed_rgb_images_of_every_base(ref: fmt.AuditSet) -> None:
    assert ref.content_hash == SHIPPED_HASH  # adding images left the content hash as it was
    images = ref.observations
    assert images is not None and images.mode == "rgb" and images.files_opened == 0
    for env_id in ref.env_ids:
        entry = images.entry["files"][env_id]
        assert {int(s) for s in entry["images"]} == {u.seed for u in ref.select(task=env_id)}
        assert (entry["height"], entry["width"]) == (128, 128)
        assert all(len(h["rgb"]) == 64 for h in entry["images"].values())
    assert images.cameras("StackCube-v1") == ["base_camera", "hand_camera"]
    unit = ref.units["StackCube-v1-seed0000"]
    rgb = unit.positive.start_images(("rgb",))["rgb"]
    assert rgb.dtype == np.uint8 and rgb.shape == (2, 128, 128, 3) and rgb.std() > 10  # a picture, not a blank
    assert obs.image_sha256(rgb) == images.entry["files"]["StackCube-v1"]["images"]["0"]["rgb"]
    assert images.verify() == 150


def test_a_set_without_images_loads_with_an_unchanged_hash(ref: fmt.AuditSet, tmp_path: Path) -> None:
    plain = copy_set(ref, tmp_path / "plain")
    for f in plain.glob("*.obs.h5"):
        f.unlink()
    manifest = json.loads((plain / fmt.MANIFEST).read_text())
    del manifest[obs.MANIFEST_KEY]
    (plain / fmt.MANIFEST).write_text(json.dumps(manifest, indent=1) + "\n")
    loaded = fmt.load(plain)
    assert loaded.content_hash == ref.content_hash and loaded.observations is None
    assert np.isfinite(score_branches(LoadedModel(Recorder(), "state", None), loaded.branches[:50])).all()
    with pytest.raises(AuditError, match="carries no camera observations; add them: wmaudit add-observations"):
        score_audit_set(LoadedModel(Recorder(("rgb",)), "image", None), loaded)


def test_a_state_only_audit_never_opens_the_image_files(ref: fmt.AuditSet, tmp_path: Path) -> None:
    damaged = copy_set(ref, tmp_path / "set")
    for f in damaged.glob("*.obs.h5"):
        f.write_bytes(b"not an HDF5 file")
    aset = fmt.load(damaged)
    state = Recorder()
    scores = score_audit_set(LoadedModel(state, "state", None), aset)
    assert np.isfinite(scores).all() and aset.observations.files_opened == 0
    assert all(b.rgb0 is None and b.depth0 is None for b in state.seen)
    with pytest.raises(AuditSetError, match="corrupted or truncated: re-render it: wmaudit add-observations"):
        score_audit_set(LoadedModel(Recorder(("rgb",)), "image", None), aset)


def test_batch_rgb0_is_filled_only_for_models_that_observe_images(ref: fmt.AuditSet) -> None:
    branches = [b for u in ref.select(split="test") for b in (u.positive, *u.negatives)]
    image = Recorder(("rgb",))
    score_branches(LoadedModel(image, "image", None), branches, batch_size=64)
    by_branch = iter(branches)
    for batch in image.seen:
        assert batch.depth0 is None and batch.rgb0.dtype == np.uint8
        cams = 2 if batch.env_id == "StackCube-v1" else 1
        assert batch.rgb0.shape == (len(batch), cams, 128, 128, 3)
        for rgb in batch.rgb0:
            assert np.array_equal(rgb, next(by_branch).start_images(("rgb",))["rgb"])
    state = Recorder()
    score_branches(LoadedModel(state, "state", None), branches, batch_size=64)
    assert all(b.rgb0 is None for b in state.seen)
    with pytest.raises(AuditSetError, match=r"has rgb observations, without depth; add them: .* --obs rgbd"):
        score_branches(LoadedModel(Recorder(("rgb", "depth")), "rgbd", None), branches[:2])


def test_attack_batches_carry_the_units_start_image(ref: fmt.AuditSet) -> None:
    unit = ref.units[sorted(u.unit_id for u in ref.select(split="test", task="StackCube-v1"))[0]]
    model = Recorder(("rgb",))

    def replay(env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        pos = unit.positive
        return Rollout(seed, actions, pos.obs, {}, np.ones(50, bool), init_state_sha256=pos.init_state_sha256,
                       goal=pos.goal)

    attack(LoadedModel(model, "image", None), ref, get_planner("cem"), AttackConfig(budget=40), replay=replay,
           progress=False, units=[unit])
    expected = unit.positive.start_images(("rgb",))["rgb"]
    assert len(model.seen) > 1
    assert all(b.rgb0.shape[0] == len(b) and (b.rgb0 == expected).all() for b in model.seen)


def test_build_names_the_obs_modes() -> None:
    res = wmaudit("build", "--obs", "infrared")
    assert res.returncode == 2 and "invalid choice" in res.stderr and "'rgb', 'rgbd'" in res.stderr


def test_damaged_images_are_refused_by_name(ref: fmt.AuditSet, tmp_path: Path) -> None:
    path = copy_set(ref, tmp_path / "set")
    push = path / obs.file_name("PushCube-v1")
    with h5py.File(push, "r+") as f:
        f["seed_0/rgb"][0, 0, 0] = f["seed_0/rgb"][0, 0, 0] ^ 1  # one pixel's value
    with pytest.raises(AuditSetError, match=r"PushCube-v1.obs.h5: the rgb image of seed 0 does not match its hash"):
        fmt.load(path).observations.verify()
    data = push.read_bytes()
    push.write_bytes(data[: len(data) // 2])
    with pytest.raises(AuditSetError, match="corrupted or truncated"):
        fmt.load(path).units["PushCube-v1-seed0000"].positive.start_images(("rgb",))
    push.unlink()
    with pytest.raises(AuditSetError, match="file is missing; re-render it"):
        fmt.load(path).observations.verify()
    manifest = json.loads((path / fmt.MANIFEST).read_text())
    manifest[obs.MANIFEST_KEY]["obs_mode"] = "infrared"
    (path / fmt.MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(AuditSetError, match=r"malformed at \$.observations.obs_mode"):
        fmt.load(path)


def test_written_sets_carry_images_only_with_their_files(ref: fmt.AuditSet, tmp_path: Path) -> None:
    units = {"PushCube-v1-seed0000", "PickCube-v1-seed0000"}
    small = subset(ref, units, tmp_path / "small")
    assert set(small.observations.entry["files"]) == {"PickCube-v1", "PushCube-v1"}
    assert small.observations.verify() == 100
    grown = fmt.load(extend(small, {}, tmp_path / "grown"))  # what corpus merge and mining write
    assert grown.observations.entry == small.observations.entry and grown.observations.verify() == 100
    bare = subset(ref, units, tmp_path / "bare", images=False)
    assert bare.observations is None and not list(bare.path.glob("*.obs.h5"))
    (small.path / obs.file_name("PushCube-v1")).unlink()
    with pytest.raises(AuditSetError, match=r"PushCube-v1.obs.h5: file is missing, so its images cannot be copied"):
        extend(fmt.load(small.path), {}, tmp_path / "lost")  # one clear line, and nothing written
    assert not (tmp_path / "lost").exists()


@requires_sim
@pytest.mark.sim
def test_rendering_again_gives_the_same_pixels_from_the_same_start(ref: fmt.AuditSet, tmp_path: Path) -> None:
    """Another process and env instance than the shipped images': bitwise equal; the image env starts where the
    state env does; a second run writes nothing; a damaged file is rendered again; rgbd adds depth, rgb as before."""
    from worldmodel_audit.sim.pool import simulator_for

    small = subset(ref, {"PushCube-v1-seed0000", "PushCube-v1-seed0003"}, tmp_path / "small", images=False)
    added = add_observations(small.path, "rgb", progress=False)
    assert (added.rendered, added.kept, added.obs_mode) == (2, 0, "rgb")
    fresh = fmt.load(small.path)
    assert fresh.content_hash == small.content_hash
    for seed in (0, 3):
        shipped = ref.observations.read("PushCube-v1", seed, ("rgb",))["rgb"]
        assert np.array_equal(fresh.observations.read("PushCube-v1", seed, ("rgb",))["rgb"], shipped)
    manifest_bytes = (small.path / fmt.MANIFEST).read_bytes()
    again = wmaudit("add-observations", "--set", str(small.path))
    assert "already present and intact; nothing written" in again.stdout, again.stderr[-2000:]
    assert (small.path / fmt.MANIFEST).read_bytes() == manifest_bytes

    start = simulator_for("PushCube-v1", obs_mode="rgb").start_images(3)
    state = simulator_for("PushCube-v1").reset(3)
    recorded = ref.units["PushCube-v1-seed0003"].positive
    assert start.init_state_sha256 == state.init_state_sha256 == recorded.init_state_sha256
    assert np.array_equal(start.goal, state.goal)
    assert np.array_equal(start.rgb, ref.observations.read("PushCube-v1", 3, ("rgb",))["rgb"])

    (small.path / obs.file_name("PushCube-v1")).write_bytes(b"damaged")
    repaired = add_observations(small.path, "rgb", progress=False)
    assert repaired.rendered == 2 and fmt.load(small.path).observations.verify() == 2
    rgbd = add_observations(small.path, "rgbd", progress=False)
    images = fmt.load(small.path).observations.read("PushCube-v1", 0, ("rgb", "depth"))
    assert rgbd.obs_mode == "rgbd" and images["depth"].dtype == np.int16 and images["depth"].shape == (1, 128, 128, 1)
    assert np.array_equal(images["rgb"], ref.observations.read("PushCube-v1", 0, ("rgb",))["rgb"])
    assert add_observations(small.path, "rgb", progress=False).rendered == 0  # rgbd holds rgb


@requires_sim
@pytest.mark.sim
def test_an_image_edited_with_its_hash_restated_is_caught_and_rendered_again(ref: fmt.AuditSet,
                                                                             tmp_path: Path) -> None:
    from worldmodel_audit.core.fileio import write_json
    from worldmodel_audit.dataset.add_observations import image_problems

    small = subset(ref, {"PushCube-v1-seed0000", "PushCube-v1-seed0003"}, tmp_path / "small")
    path = small.path / obs.file_name("PushCube-v1")
    entry = small.observations.entry
    images = {int(seed): small.observations.read("PushCube-v1", int(seed), ("rgb",))
              for seed in entry["files"]["PushCube-v1"]["images"]}
    images[3]["rgb"][0, 40:80, 40:80] = 255  # a white square painted over the cube ...
    hashes = obs.write_task_file(path, images)  # ... and every hash restated
    manifest = json.loads((small.path / fmt.MANIFEST).read_text())
    manifest[obs.MANIFEST_KEY]["files"]["PushCube-v1"]["images"] = hashes
    write_json(small.path / fmt.MANIFEST, manifest)
    edited = fmt.load(small.path)
    assert edited.observations.verify() == len(images)  # the hashes agree with the edit: only a render can tell
    assert [p["unit_id"] for p in image_problems(edited)] == ["PushCube-v1 seed 3"]
    again = add_observations(small.path, "rgb", progress=False)
    assert (again.rendered, again.kept) == (1, 1)
    fixed = fmt.load(small.path)
    assert image_problems(fixed) == []
    assert np.array_equal(fixed.observations.read("PushCube-v1", 3, ("rgb",))["rgb"],
                          ref.observations.read("PushCube-v1", 3, ("rgb",))["rgb"])


def test_images_agree_bitwise_or_within_the_renderer_tolerance() -> None:
    from worldmodel_audit.core.defaults import IMAGE_FRACTION, IMAGE_LEVELS

    image = np.zeros((1, 100, 100, 3), np.uint8)
    noisy = image.copy()
    noisy[0, :10, :10] = IMAGE_LEVELS  # every pixel within the levels
    assert obs.images_agree(image, image) and obs.images_agree(image, noisy)
    few, many = image.copy(), image.copy()
    few.reshape(-1)[: int(IMAGE_FRACTION * few.size)] = 255  # a renderer's few stray pixels
    many[0, 40:60, 40:60] = 255  # a painted patch
    assert obs.images_agree(image, few) and not obs.images_agree(image, many)
    assert not obs.images_agree(image, image[..., :2])


def planner_counterexample(unit: fmt.ContrastUnit, found_on: str) -> Any:
    """A planner's counterexample of `unit` (its first negative as the pick), recorded as found on `found_on`."""
    from worldmodel_audit.store import corpus

    pos, neg = unit.positive, unit.negatives[0]
    return corpus.Counterexample(
        env_id=unit.env_id, seed=unit.seed, unit_id=unit.unit_id, operator="planner-cem", family=corpus.PLANNER_FAMILY,
        params={}, actions=neg.actions.tolist(), valid_actions=pos.actions.tolist(), phases=pos.phases or [],
        obs0=pos.obs[0].tolist(), goal=pos.goal.tolist(), init_state_sha256=pos.init_state_sha256, score_valid=0.5,
        score_invalid=0.5, threshold=None, mode="planner", sim_success=False, final_predicates={},
        model={"spec": "image", "content_hash": "image"}, audit_set={"path": found_on, "content_hash": "x"},
        versions={})


def failing_replay(unit: fmt.ContrastUnit) -> Any:
    """A stand-in simulator: every plan fails from the unit's start."""
    pos = unit.positive
    return lambda env_id, seed, actions: Rollout(seed, actions, pos.obs, {}, np.zeros(50, bool),
                                                 init_state_sha256=pos.init_state_sha256, goal=pos.goal)


def test_recheck_scores_an_image_model_with_the_start_images_of_the_set_it_was_found_on(ref: fmt.AuditSet,
                                                                                       tmp_path: Path) -> None:
    from worldmodel_audit import search
    from worldmodel_audit.store import corpus

    unit = ref.units["StackCube-v1-seed0000"]
    image = Recorder(("rgb",))
    check = search.recheck(planner_counterexample(unit, "reference"), LoadedModel(image, "image", None),
                           failing_replay(unit))
    assert check.still_false_success and check.score_valid == check.score_invalid == 0.5
    [batch] = image.seen
    assert (batch.rgb0 == unit.positive.start_images(("rgb",))["rgb"]).all() and batch.rgb0.shape[0] == 2
    lost = planner_counterexample(unit, str(tmp_path / "gone"))
    with pytest.raises(AuditError, match=r"does not load here .*pass the set \(--set\)"):
        search.recheck(lost, LoadedModel(Recorder(("rgb",)), "image", None), failing_replay(unit))
    other = subset(ref, {"PushCube-v1-seed0000"}, tmp_path / "other")
    with pytest.raises(AuditError, match="holds no start of StackCube-v1 seed 0"):
        corpus.start_images_of(lost, LoadedModel(image, "image", None), other)
    assert corpus.start_images_of(lost, LoadedModel(Recorder(), "state", None)) is None  # a state model reads none


IMAGE_MODEL = '''
import numpy as np

class Brightness:
    """An image model: scores every candidate by its start's mean brightness (it needs Batch.rgb0)."""

    observes = ("rgb",)

    def score(self, batch):
        assert batch.rgb0 is not None and len(batch.rgb0) == len(batch)
        return batch.rgb0.reshape(len(batch), -1).mean(1) / 255.0

def make():
    return Brightness()
'''


def test_shrink_scores_an_image_model_on_the_start_images(ref: fmt.AuditSet, tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch,
                                                          capsys: pytest.CaptureFixture) -> None:
    from worldmodel_audit import cli
    from worldmodel_audit.cli import common as cli_common
    from worldmodel_audit.store import corpus

    unit = ref.units["StackCube-v1-seed0000"]
    path, _ = corpus.save(planner_counterexample(unit, str(tmp_path / "gone")), tmp_path / "corpus")
    (tmp_path / "image_model.py").write_text(IMAGE_MODEL)
    monkeypatch.setattr(cli_common, "replay_for", lambda *a, **kw: failing_replay(unit))
    spec = f"{tmp_path / 'image_model.py'}:make"
    assert cli.main(["shrink", str(path), "--world-model", spec, "--set", "reference"]) == 0
    assert "changed steps" in capsys.readouterr().out
    assert cli.main(["shrink", str(path), "--world-model", spec]) == 2  # the recorded set is gone: say --set
    assert "pass the set (--set)" in capsys.readouterr().err
