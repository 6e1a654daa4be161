"""Hostile inputs for the fault tests: model files that carry code, HDF5 files that read elsewhere or declare
terabytes, nested JSON, hostile counterexamples, and a stand-in simulator (none of them needs ManiSkill).

Every security input writes the file `<tmp>/MARKER` if its code ever runs; the fault tests assert it never does.
"""

from __future__ import annotations

import io
import json
import shutil
import zipfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import h5py
import numpy as np
from conftest import make_rollout

from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.search.intervention import Intervention
from worldmodel_audit.search.outcome import Evaluation
from worldmodel_audit.sim.rollout import Rollout
from worldmodel_audit.store import corpus
from worldmodel_audit.tasks.plan import Plan

REF = fmt.load(fmt.REFERENCE_SET)
MARKER = "MARKER"


def marker(tmp: Path) -> Path:
    return tmp / MARKER


def writes_marker(tmp: Path) -> str:
    """Python source that creates the marker file (what a payload runs)."""
    return f"open({str(marker(tmp))!r}, 'w').write('code ran')"


def deep_json(depth: int = 100_000) -> str:
    return "[" * depth + "]" * depth


# ---- model files that carry code -----------------------------------------------------------------------------


class _Payload:
    """A pickle that runs `code` when unpickled."""

    def __init__(self, code: str):
        self.code = code

    def __reduce__(self) -> tuple:
        return exec, (self.code,)


def _tiny_program(path: Path) -> None:
    import torch

    class Tiny(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.w = torch.nn.Parameter(torch.ones(4))

        def forward(self, obs0: torch.Tensor, goal: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
            return torch.sigmoid(actions.sum((1, 2)) * 0 + self.w.sum())

    example = (torch.zeros(2, 3), torch.zeros(2, 3), torch.zeros(2, 5, 4))
    torch.export.save(torch.export.export(Tiny(), example), str(path))


def _torch_saved(obj: Any) -> bytes:
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def _rewrite_zip(path: Path, edit: Callable[[dict[str, bytes]], None]) -> None:
    with zipfile.ZipFile(path) as z:
        members = {name: z.read(name) for name in z.namelist()}
    edit(members)
    with zipfile.ZipFile(path, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)


def pt2_with(tmp: Path, where: str) -> str:
    """A torch.export archive whose member `where` holds a pickle that writes the marker (or, for `aotinductor`, a
    compiled-code member): `sample_inputs`, `weight` (a weight stored as a pickle) or `opaque` (an opaque object)."""
    path = tmp / f"evil-{where}.pt2"
    _tiny_program(path)
    code = writes_marker(tmp)

    def edit(members: dict[str, bytes]) -> None:
        root = next(iter(members)).split("/")[0]
        if where == "sample_inputs":
            members[f"{root}/data/sample_inputs/model.pt"] = _torch_saved(_Payload(code))
        elif where == "weight":
            key = f"{root}/data/weights/model_weights_config.json"
            config = json.loads(members[key])
            entry = next(iter(config["config"].values()))
            entry["use_pickle"] = True
            members[f"{root}/data/weights/{entry['path_name']}"] = _torch_saved(_Payload(code))
            members[key] = json.dumps(config).encode()
        elif where == "opaque":
            import pickle

            key = f"{root}/data/constants/model_constants_config.json"
            members[key] = json.dumps({"config": {"obj": {"path_name": "opaque_obj_0", "is_param": False,
                                                          "use_pickle": True, "tensor_meta": None}}}).encode()
            members[f"{root}/data/constants/opaque_obj_0"] = pickle.dumps(_Payload(code))
        else:
            members[f"{root}/data/aotinductor/model/model.so"] = b"\x7fELF not really"

    _rewrite_zip(path, edit)
    return str(path)


def user_model(tmp: Path, body: str, name: str = "user_model") -> str:
    path = tmp / f"{name}.py"
    path.write_text(body)
    return f"{path}:make"


def marker_model(tmp: Path) -> str:
    """A model file that writes the marker when it is imported."""
    return user_model(tmp, f"{writes_marker(tmp)}\ndef make():\n    pass\n", "marker_model")


def onnx_with_record(tmp: Path, record: dict[str, Any]) -> str:
    """A tiny ONNX graph (obs0, goal, actions -> score) carrying `record` as its worldmodel_audit.json."""
    import onnx
    from onnx import TensorProto, helper

    inputs = [helper.make_tensor_value_info("obs0", TensorProto.FLOAT, ["B", "D"]),
              helper.make_tensor_value_info("goal", TensorProto.FLOAT, ["B", 3]),
              helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["B", "H", "A"])]
    out = helper.make_tensor_value_info("score", TensorProto.FLOAT, ["B"])
    graph = helper.make_graph([helper.make_node("ReduceMean", ["goal"], ["score"], keepdims=0, axes=[1])], "g",
                              inputs, [out])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    helper.set_model_props(model, {"worldmodel_audit.json": json.dumps(record)})
    path = tmp / "model.onnx"
    onnx.save(model, str(path))
    return str(path)


def onnx_with_external_data(tmp: Path, bias: float = 0.25) -> Path:
    """A tiny ONNX graph (score = mean(goal) + bias) whose bias tensor lies in the external-data file `weights.bin`
    beside it."""
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    inputs = [helper.make_tensor_value_info("obs0", TensorProto.FLOAT, ["B", "D"]),
              helper.make_tensor_value_info("goal", TensorProto.FLOAT, ["B", 3]),
              helper.make_tensor_value_info("actions", TensorProto.FLOAT, ["B", "H", "A"])]
    out = helper.make_tensor_value_info("score", TensorProto.FLOAT, ["B"])
    nodes = [helper.make_node("ReduceMean", ["goal"], ["mean"], keepdims=0, axes=[1]),
             helper.make_node("Add", ["mean", "bias"], ["score"])]
    bias_tensor = numpy_helper.from_array(np.array([bias], np.float32), "bias")
    graph = helper.make_graph(nodes, "g", inputs, [out], initializer=[bias_tensor])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)])
    model.ir_version = 8
    path = tmp / "external.onnx"
    onnx.save(model, str(path), save_as_external_data=True, location="weights.bin", size_threshold=0)
    return path


def checkpoint_with(tmp: Path, config: str) -> str:
    """A safetensors checkpoint of the mlp architecture whose config is the raw JSON text `config`."""
    import torch
    from safetensors.torch import save_file

    path = tmp / "cfg.safetensors"
    meta = f'{{"format": 1, "architecture": "mlp", "config": {config}}}'
    save_file({"w": torch.zeros(1)}, str(path), metadata={"worldmodel_audit": meta})
    return str(path)


# ---- sets whose HDF5 reads other files, or declares terabytes --------------------------------------------------


def set_copy(tmp: Path, name: str = "copy") -> Path:
    return Path(shutil.copytree(fmt.REFERENCE_SET, tmp / name))


def merge_set(tmp: Path, name: str = "copy") -> Path:
    """The shipped set cut down to its PickCube unit that `counterexample` names and one unit of each other split,
    written as any set is (no start images): what a merge needs of a set, at a fiftieth of the bytes to rewrite."""
    from worldmodel_audit.dataset import writing
    from worldmodel_audit.dataset.summary import summarize

    unit = pick_unit()
    keep = {unit.unit_id} | {next(u.unit_id for u in REF.select(split=s, task=unit.env_id)) for s in ("train", "val")}
    doc = json.loads((REF.path / REF.manifest["files"][unit.env_id]["json"]).read_text())
    doc.pop("episodes")
    items = [({**b.meta, "episode_id": i}, b.arrays)
             for i, b in enumerate(b for b in REF.branches if b.env_id == unit.env_id and b.unit_id in keep)]
    excluded = [e for e in REF.manifest.get("excluded", []) if e["env_id"] == unit.env_id]
    manifest = {k: v for k, v in REF.manifest.items() if k not in ("files", "content_hash", "schema", "observations")}
    manifest |= {"excluded": excluded, **summarize([m for m, _ in items], excluded)}
    return writing.write(tmp / name, manifest, {unit.env_id: (doc, items)})


def rehash(root: Path) -> None:
    """Recompute every data hash and the content hash (what an attacker who edits a set can do)."""
    manifest = json.loads((root / fmt.MANIFEST).read_text())
    episodes = {}
    for env_id, entry in manifest["files"].items():
        doc = json.loads((root / entry["json"]).read_text())
        with h5py.File(root / entry["h5"], "r") as f:
            for meta in doc["episodes"]:
                meta["data_sha256"] = fmt.data_sha256(dict(_plain_read(f[f"traj_{meta['episode_id']}"])))
        (root / entry["json"]).write_text(json.dumps(doc))
        episodes[env_id] = doc["episodes"]
    manifest["content_hash"] = fmt.content_hash(manifest, episodes)
    (root / fmt.MANIFEST).write_text(json.dumps(manifest))


def _plain_read(group: h5py.Group, prefix: str = ""):
    for key, item in group.items():
        if isinstance(item, h5py.Group):
            yield from _plain_read(item, f"{prefix}{key}/")
        else:
            yield f"{prefix}{key}", item[()]


def push_only(copy: Path) -> dict:
    """Remove every task but PushCube, and the start images, from a set copy; its manifest (not yet written)."""
    manifest = json.loads((copy / fmt.MANIFEST).read_text())
    manifest.pop("observations", None)
    for env_id in [t for t in manifest["files"] if t != "PushCube-v1"]:
        for key in ("h5", "json"):
            (copy / manifest["files"][env_id][key]).unlink()
        del manifest["files"][env_id]
    for extra in copy.glob("*.obs.h5"):
        extra.unlink()
    return manifest


def small_set(tmp: Path, name: str = "small") -> Path:
    """A copy holding only the first PushCube unit's branches (and no images), hashes recomputed: a set whose
    simulator work takes seconds."""
    copy = set_copy(tmp, name)
    manifest = push_only(copy)
    doc = json.loads((copy / "PushCube-v1.json").read_text())
    first = doc["episodes"][0]["unit_id"]
    doc["episodes"] = [m for m in doc["episodes"] if m["unit_id"] == first]
    manifest["files"]["PushCube-v1"]["episodes"] = len(doc["episodes"])
    (copy / "PushCube-v1.json").write_text(json.dumps(doc))
    (copy / fmt.MANIFEST).write_text(json.dumps(manifest))
    rehash(copy)
    return copy


def h5_obs_elsewhere(tmp: Path, how: str) -> Path:
    """A copy whose PushCube traj_0/obs reads a file outside the set (`external` storage, a `virtual` dataset or
    an external `link`), every hash recomputed; `terabytes`: obs declares 27 TiB (left unhashed)."""
    copy = set_copy(tmp)
    with h5py.File(copy / "PushCube-v1.h5", "r+") as f:
        group = f["traj_0"]
        obs = group["obs"][()]
        del group["obs"]
        if how == "terabytes":
            group.create_dataset("obs", shape=(2**38, obs.shape[1]), dtype="f4", chunks=(64, obs.shape[1]))
            return copy
        secret = tmp / "secret.bin"
        secret.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n" * (obs.nbytes // 32 + 1))
        if how == "external":
            group.create_dataset("obs", obs.shape, obs.dtype, external=[(str(secret), 0, obs.nbytes)])
        else:
            source = tmp / "secret.h5"
            with h5py.File(source, "w") as s:
                s.create_dataset("data", data=np.frombuffer(secret.read_bytes()[:obs.nbytes], obs.dtype)
                                 .reshape(obs.shape))
            if how == "virtual":
                layout = h5py.VirtualLayout(obs.shape, obs.dtype)
                layout[:] = h5py.VirtualSource(str(source), "data", obs.shape)
                group.create_virtual_dataset("obs", layout)
            else:
                group["obs"] = h5py.ExternalLink(str(source), "/data")
    rehash(copy)
    return copy


def duplicated_positive(tmp: Path) -> Path:
    """A copy in which a unit has two positive branches (the second a copy of the first), hashes recomputed."""
    copy = set_copy(tmp)
    doc = json.loads((copy / "PushCube-v1.json").read_text())
    first = next(m for m in doc["episodes"] if m["role"] == "positive")
    new_id = len(doc["episodes"])
    with h5py.File(copy / "PushCube-v1.h5", "r+") as f:
        f.copy(f[f"traj_{first['episode_id']}"], f"traj_{new_id}")
    doc["episodes"].append({**first, "episode_id": new_id})
    (copy / "PushCube-v1.json").write_text(json.dumps(doc))
    manifest = json.loads((copy / fmt.MANIFEST).read_text())
    manifest["files"]["PushCube-v1"]["episodes"] += 1
    (copy / fmt.MANIFEST).write_text(json.dumps(manifest))
    rehash(copy)
    return copy


# ---- counterexamples ------------------------------------------------------------------------------------------


def pick_unit() -> fmt.ContrastUnit:
    return next(u for u in REF.select(split="test", task="PickCube-v1"))


def counterexample(open_steps: int = 20, valid: np.ndarray | None = None, spec: str = "toy") -> corpus.Counterexample:
    """A consistent open-lift counterexample of the shipped set's first PickCube test unit (its a⁺ is `valid`,
    default the unit's own, and a⁻ that operator applied to it)."""
    unit = pick_unit()
    if valid is not None:
        positive = unit.positive
        edited = fmt.Branch(positive.env_id, positive.meta, {**positive.loaded, "actions": valid})
        unit = fmt.ContrastUnit(unit.unit_id, unit.env_id, unit.seed, unit.split, edited, unit.negatives)
    iv = Intervention(unit, get_operator("open-lift"), {"open_steps": open_steps})
    rollout = make_rollout(unit.seed, success=False, digest=unit.positive.init_state_sha256,
                           goal=tuple(unit.positive.goal))
    ev = Evaluation(iv, rollout, True, 0.4, 0.9, None, "planner")
    return corpus.from_evaluation(ev, LoadedModel(None, spec, spec), REF)


def corpus_of(tmp: Path, *docs: dict[str, Any], name: str = "corpus") -> Path:
    root = tmp / name
    root.mkdir(exist_ok=True)
    for i, doc in enumerate(docs):
        (root / f"cx{i}.json").write_text(json.dumps(doc))
    return root


def with_changes(**changes: Any) -> dict[str, Any]:
    return counterexample().to_json() | changes


def with_other_valid(tmp: Path) -> Path:
    """Two consistent counterexamples of one unit, the second with an edited a⁺ (and its own a⁻)."""
    unit = pick_unit()
    edited = unit.positive.actions.copy()
    edited[:, :3] *= 0.5
    assert Plan.from_json(edited, unit.positive.phases) is not None
    return corpus_of(tmp, counterexample().to_json(), counterexample(15, edited).to_json())


def planner_counterexample(spec: str) -> dict[str, Any]:
    """A planner's counterexample whose model is `spec` (what `wmaudit shrink` would re-score)."""
    cx = counterexample(spec=spec)
    return cx.to_json() | {"operator": "planner-cem", "family": corpus.PLANNER_FAMILY, "params": {},
                           "found_by": "planner:cem"}


# ---- a stand-in simulator -------------------------------------------------------------------------------------


def fake_replay(source: Any = None, **_: Any) -> Callable[[str, int, np.ndarray], Rollout]:
    """Replays without ManiSkill: every replay starts at the shipped set's recorded start of its seed, and succeeds
    only when its actions are that unit's valid branch."""
    def replay(env_id: str, seed: int, actions: np.ndarray) -> Rollout:
        unit = next(u for u in REF.units.values() if (u.env_id, u.seed) == (env_id, int(seed)))
        pos = unit.positive
        succeeded = np.array_equal(np.asarray(actions, np.float32), pos.actions)
        success = np.zeros(len(actions), bool)
        success[-1] = succeeded
        arrays = pos.arrays
        return Rollout(int(seed), np.asarray(actions, np.float32), pos.obs.copy(),
                       {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("env_states/")}, success,
                       success.copy(), np.zeros(len(actions), bool), {k: success.copy() for k in pos.predicates},
                       pos.init_state_sha256, pos.goal.copy())

    return replay


def fake_sim(monkeypatch: Any) -> None:
    """Every replay the CLI, the attack and the corpus build is `fake_replay`."""
    from worldmodel_audit.cli import common as cli
    from worldmodel_audit.planning import attack
    from worldmodel_audit.store import merge as corpus_merge

    for module in (cli, attack, corpus_merge):
        monkeypatch.setattr(module, "replay_for", fake_replay)
