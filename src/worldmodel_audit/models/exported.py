"""Self-describing model files: TorchScript, `torch.export` programs and ONNX graphs, and a user's own torch class.

Each is called with the Batch's arrays by name: its inputs are some of `obs0` [B, D], `goal` [B, G], `actions`
[B, H, A] (float32), `task_index` [B] and `seeds` [B] (int64), and the camera images at s0, `rgb0` (uint8 [B, cams,
H, W, 3]) and `depth0` (int16 [B, cams, H, W, 1]); it returns scores [B] or [B, 1]. Taking an image input is what
declares that it observes images. A file may carry a
JSON record (`worldmodel_audit.json`: an extra file of a TorchScript or `.pt2` archive, a metadata entry of an ONNX
graph) with `tasks` (env ids, in the order `task_index` counts them), `score_kind` (`probability` or `objective`),
`content_hash` and `control_mode` (the ManiSkill control mode of its actions). No Python code from the file runs:
TorchScript and `.pt2` hold graphs of torch operators run by torch's own interpreter, ONNX graphs run in onnxruntime;
a `.pt2` member that torch would unpickle or load as compiled code is refused before torch opens the file.
"""

from __future__ import annotations

import hashlib
import inspect
import io
import json
import re
import zipfile
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import sha256_file
from worldmodel_audit.core.validation import check_document
from worldmodel_audit.models.protocol import SCORE_KINDS, Batch

INPUTS = ("obs0", "goal", "actions", "task_index", "seeds", "rgb0", "depth0")
IMAGE_INPUTS = {"rgb0": "rgb", "depth0": "depth"}  # input name -> the image kind it observes
RECORD = "worldmodel_audit.json"
_TEXT = {"type": ["string", "null"]}
RECORD_SCHEMA = {"type": "object", "properties": {
    "tasks": {"type": ["array", "null"], "items": {"type": "string"}}, "score_kind": {"type": "string"},
    "content_hash": _TEXT, "control_mode": _TEXT}}
SIGNATURE_HINT = ("the calling convention is forward(obs0, goal, actions[, task_index]) -> scores [B] or [B, 1]; "
                  "see docs/how-to/model-formats.md, 'The calling convention'")


class NamedInputModel:
    """A WorldModel over a callable that takes the Batch's arrays by input name."""

    def __init__(self, call: Callable[[dict[str, np.ndarray]], Any], inputs: list[str], source: str,
                 record: Mapping[str, Any], module: Any = None):
        unknown = [n for n in inputs if n not in INPUTS]
        if unknown:
            raise AuditError(f"{source}: inputs {unknown} are not Batch arrays; {SIGNATURE_HINT}")
        check_document({k: list(v) if isinstance(v, tuple) else v for k, v in record.items()}, RECORD_SCHEMA,
                       f"{source}: its {RECORD} record")
        self._call, self.inputs, self.source, self._module = call, inputs, source, module
        self.observes = tuple(kind for name, kind in IMAGE_INPUTS.items() if name in inputs)
        self.tasks = tuple(record["tasks"]) if record.get("tasks") else None
        self.score_kind = record.get("score_kind", "probability")
        if self.score_kind not in SCORE_KINDS:
            raise AuditError(f"{source}: score_kind {self.score_kind!r} is not one of {', '.join(SCORE_KINDS)}")
        if "task_index" in inputs and self.tasks is None:
            raise AuditError(f"{source}: it takes task_index, so it must declare its `tasks` (in index order) in "
                             f"its {RECORD} record")
        if record.get("content_hash"):
            self.content_hash = str(record["content_hash"])
        if record.get("control_mode"):
            self.control_mode = str(record["control_mode"])  # the actions' mode; audited only on sets in it

    def feed(self, batch: Batch) -> dict[str, np.ndarray]:
        arrays = {"obs0": batch.obs0, "goal": batch.goal, "actions": batch.actions, "seeds": batch.seeds,
                  "rgb0": batch.rgb0, "depth0": batch.depth0}
        if "task_index" in self.inputs:
            arrays["task_index"] = np.full(len(batch), self.tasks.index(batch.env_id), np.int64)  # type: ignore[union-attr]
        return {name: arrays[name] for name in self.inputs}

    def score(self, batch: Batch) -> Any:
        return self._call(self.feed(batch))

    @property
    def differentiable(self) -> bool:
        """A torch module that takes `actions`: gradient planners can ascend its score."""
        return self._module is not None and "actions" in self.inputs

    def score_and_grad(self, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
        """Scores [B] and d score / d actions [B, H, A], by autograd through the torch module."""
        if not self.differentiable:
            raise AuditError(f"{self.source}: not a torch module taking actions, so it has no action gradient")
        return torch_score_and_grad(self._module, self.feed(batch))


def _torch_call(module: Any) -> Callable[[dict[str, np.ndarray]], Any]:
    import torch

    def call(feed: dict[str, np.ndarray]) -> Any:
        with torch.no_grad():
            return module(*(torch.from_numpy(np.ascontiguousarray(v)) for v in feed.values()))  # in input order

    return call


def torch_score_and_grad(module: Any, feed: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Run `module` on the feed (in input order) and differentiate the summed scores with respect to `actions`."""
    import torch

    tensors = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in feed.items()}
    actions = tensors["actions"] = tensors["actions"].clone().requires_grad_(True)
    with torch.enable_grad():
        scores = module(*tensors.values()).reshape(len(actions), -1)[:, 0]
        (grad,) = torch.autograd.grad(scores.sum(), actions)
    return scores.detach().double().numpy(), grad.double().numpy()


def _record(text: str | bytes, source: str) -> dict[str, Any]:
    if not text:
        return {}
    try:
        record = json.loads(text)
    except (ValueError, RecursionError) as exc:
        raise AuditError(f"{source}: its {RECORD} record is not valid JSON ({exc})") from exc
    if not isinstance(record, dict):
        raise AuditError(f"{source}: its {RECORD} record must be a JSON object")
    return record


def is_torchscript(path: Path) -> bool:
    """A zip written by torch.jit.save (it holds TorchScript code), not by torch.save."""
    try:
        with zipfile.ZipFile(path) as z:
            return any("/code/" in name for name in z.namelist())
    except (OSError, zipfile.BadZipFile):
        return False


def load_torchscript(path: Path, declared: Mapping[str, Any] | None = None) -> NamedInputModel:
    import torch

    extra = {RECORD: ""}
    try:
        module = torch.jit.load(str(path), map_location="cpu", _extra_files=extra)
    except Exception as exc:
        raise AuditError(f"{path}: not a loadable TorchScript file ({type(exc).__name__}: {exc})") from exc
    module.eval()
    inputs = [a.name for a in module.forward.schema.arguments[1:]]
    return NamedInputModel(_torch_call(module), inputs, str(path),
                           {**_record(extra[RECORD], str(path)), **(declared or {})}, module)


# What a torch.export archive of plain tensors holds (below its root folder). torch unpickles other members (weights
# or constants stored as pickles, opaque objects, sample inputs it cannot read weights-only) with a full unpickler,
# and loads compiled AOTInductor code: an archive with any of them is refused before torch opens it.
PT2_MEMBERS = re.compile(r"archive_format|archive_version|byteorder|\.data/version|\.data/serialization_id|"
                         r"extra/[^/]+|models/[^/]+\.json|data/sample_inputs/[^/]+\.pt|"
                         r"data/weights/(weight_\d+|[^/]+_weights_config\.json)|"
                         r"data/constants/(tensor_\d+|[^/]+_constants_config\.json)")


def check_pt2(data: bytes, source: str) -> None:
    """Refuse a `.pt2` archive unless every member is one torch reads without running code: JSON, raw tensor bytes,
    and sample inputs that `torch.load(weights_only=True)` reads (so torch never falls back to a full unpickler)."""
    import torch

    def refuse(why: str) -> AuditError:
        return AuditError(f"{source}: refusing to load it: {why} (nothing from it was run; export the model with "
                          "torch.export.save from plain tensors)")

    try:
        with zipfile.ZipFile(io.BytesIO(data)) as z:
            members = {name: z.read(name) for name in z.namelist() if not name.endswith("/")}
    except (zipfile.BadZipFile, OSError, ValueError) as exc:
        raise AuditError(f"{source}: not a torch.export archive ({exc})") from exc
    roots = {name.split("/", 1)[0] for name in members}
    if len(roots) != 1 or any("/" not in name for name in members):
        raise refuse("its members do not lie in one archive folder")
    for name, body in members.items():
        member = name.split("/", 1)[1]
        if not PT2_MEMBERS.fullmatch(member):
            raise refuse(f"its member {member!r} is not part of a program of plain tensors (compiled code or a "
                         "pickled object)")
        if member.endswith(("_weights_config.json", "_constants_config.json")) and _pickled_payloads(body):
            raise refuse(f"{member} stores {', '.join(_pickled_payloads(body))} as a pickle")
        if member.startswith("data/sample_inputs/"):
            try:
                torch.load(io.BytesIO(body), weights_only=True)
            except Exception as exc:
                raise refuse(f"its sample inputs {member} are a pickle of more than tensors "
                             f"({type(exc).__name__})") from None


def _pickled_payloads(config: bytes) -> list[str]:
    """The entries of a weights or constants config that torch would unpickle (or that are not tensor files)."""
    try:
        entries = json.loads(config)["config"]
        return [str(name) for name, e in entries.items()
                if e.get("use_pickle") or not re.fullmatch(r"(weight|tensor)_\d+", str(e.get("path_name")))]
    except (ValueError, KeyError, TypeError, AttributeError, RecursionError):
        return ["its entries (unreadable)"]


def load_exported_program(path: Path, declared: Mapping[str, Any] | None = None) -> NamedInputModel:
    import torch
    from torch.export.graph_signature import InputKind

    extra = {RECORD: ""}
    data = path.read_bytes()  # checked and loaded from the same bytes
    check_pt2(data, str(path))
    try:
        program = torch.export.load(io.BytesIO(data), extra_files=extra)
    except Exception as exc:
        raise AuditError(f"{path}: not a loadable torch.export program ({type(exc).__name__}: {exc})") from exc
    inputs = [s.arg.name for s in program.graph_signature.input_specs if s.kind == InputKind.USER_INPUT]
    module = program.module()
    return NamedInputModel(_torch_call(module), inputs, str(path),
                           {**_record(extra[RECORD], str(path)), **(declared or {})}, module)


def load_onnx(path: Path, declared: Mapping[str, Any] | None = None) -> NamedInputModel:
    try:
        import onnxruntime as ort
    except ImportError as exc:
        raise AuditError(f"{path}: ONNX models need onnxruntime: pip install 'worldmodel-audit[onnx]'") from exc
    try:
        session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    except Exception as exc:
        raise AuditError(f"{path}: not a loadable ONNX model ({type(exc).__name__}: {exc})") from exc
    meta = session.get_modelmeta().custom_metadata_map
    inputs = [i.name for i in session.get_inputs()]

    def call(feed: dict[str, np.ndarray]) -> Any:
        return session.run(None, feed)[0]

    return NamedInputModel(call, inputs, str(path), {**_record(meta.get(RECORD, ""), str(path)), **(declared or {})})


# The ONNX messages that can hold tensors, as {message: {field number: message type of that field}}, and the tensor
# field that lists external data (`external_data`: key/value entries, the key `location` naming the file).
_ONNX_FIELDS = {"model": {7: "graph", 20: "training", 25: "function"}, "training": {1: "graph", 2: "graph"},
                "graph": {1: "node", 5: "tensor", 15: "sparse"}, "function": {7: "node"}, "node": {5: "attribute"},
                "attribute": {5: "tensor", 6: "graph", 10: "tensor", 11: "graph", 22: "sparse", 23: "sparse"},
                "sparse": {1: "tensor", 2: "tensor"}, "tensor": {13: "entry"}}


def _varint(data: bytes, at: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if at >= len(data) or shift > 63:
            raise ValueError("a truncated varint")
        byte = data[at]
        value, at, shift = value | (byte & 0x7F) << shift, at + 1, shift + 7
        if byte < 0x80:
            return value, at


def _fields(data: bytes) -> Iterator[tuple[int, bytes | None]]:
    """(field number, bytes of a length-delimited field or None) of one protobuf message."""
    at = 0
    while at < len(data):
        tag, at = _varint(data, at)
        wire = tag & 7
        if wire == 0:
            _, at = _varint(data, at)
        elif wire in (1, 5):
            at += 8 if wire == 1 else 4
        elif wire == 2:
            size, at = _varint(data, at)
            if at + size > len(data):
                raise ValueError("a field runs past the end")
            yield tag >> 3, data[at:at + size]
            at += size
            continue
        else:
            raise ValueError(f"wire type {wire}")
        yield tag >> 3, None


def onnx_external_data(data: bytes) -> list[str]:
    """The external-data file names (`location`) of every tensor of an ONNX model's bytes, sorted, once each."""
    found, stack = set(), [("model", data)]
    while stack:
        kind, body = stack.pop()
        if kind == "entry":
            entry = {number: value for number, value in _fields(body)}
            if entry.get(1) == b"location" and entry.get(2) is not None:
                found.add(entry[2].decode("utf-8", "replace"))
            continue
        fields = _ONNX_FIELDS[kind]
        stack += [(fields[number], value) for number, value in _fields(body) if number in fields and value is not None]
    return sorted(found)


def onnx_content_hash(path: Path) -> str:
    """What keys an ONNX model's cached scores: the sha256 of its file, and of each external-data file it names (so
    editing the weights beside it gives new scores, not stale cached ones)."""
    digest = sha256_file(path)
    try:
        names = onnx_external_data(path.read_bytes())
    except (ValueError, UnicodeError) as exc:
        raise AuditError(f"{path}: cannot read its tensors' external data ({exc})") from exc
    if not names:
        return digest
    h = hashlib.sha256(digest.encode())
    for name in names:
        data = path.parent / name
        h.update(f"\0{name}\0{sha256_file(data) if data.is_file() else 'missing'}".encode())
    return h.hexdigest()


def from_module(module: Any, source: str, declared: Mapping[str, Any] | None = None) -> Any:
    """A user's torch module as a WorldModel: its own `score(batch)` if it has one, else its forward by input name
    (`declared`: `tasks` and `score_kind` given from outside, over the module's own)."""
    if callable(getattr(module, "score", None)):
        return module
    if hasattr(module, "eval"):
        module.eval()
    inputs = [p for p in inspect.signature(module.forward).parameters if p != "self"]
    record = {k: getattr(module, k) for k in ("tasks", "score_kind", "content_hash", "control_mode")
              if hasattr(module, k)}
    return NamedInputModel(_torch_call(module), inputs, source, {**record, **(declared or {})}, module)
