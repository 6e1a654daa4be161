"""Model specs: resolve what a user passes as `--world-model` into a LoadedModel, executing no code from files.

A model spec is one of:
  * a model file: TorchScript (`.pt`/`.ts` from torch.jit.save), a torch.export program (`.pt2`), ONNX (`.onnx`),
    the project's checkpoints (`.safetensors` with a config naming a registered architecture, `.pt` read with
    `torch.load(weights_only=True)`), or a state dict (`.pt`, `.safetensors`) with the user's class;
  * `module.path:factory` or `path/to/file.py:factory`: user code whose factory returns a WorldModel (keyword
    arguments from `--world-model-arg KEY=VALUE`);
  * `reference:<name>`: a model shipped with the package.

Any of them may be given `score_kind` and `tasks` from outside (`--world-model-score-kind`, `--world-model-tasks`)
over what it declares itself, so a file need not be saved again; `as_loaded` also takes a live model object.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import json
import os
import sys
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import sha256_file
from worldmodel_audit.core.usercode import check_timeout, guarded
from worldmodel_audit.models import checkpoint, exported, isolated
from worldmodel_audit.models.protocol import OBSERVATION_KINDS, SCORE_KINDS, LoadedModel

MODEL_FILE_SUFFIXES = (".safetensors", ".pt", ".pth", ".ts", ".pt2", ".onnx")


def _import_target(target: str) -> Any:
    """Import `module.path` or the Python file `path/to/file.py`."""
    if target.endswith(".py") or os.sep in target:
        path = Path(target)
        if path.suffix != ".py":
            raise AuditError(f"model spec: {path} is not a Python file (expected path/to/file.py:factory)")
        if not path.is_file():
            raise AuditError(f"model spec: no such file {path}")
        name = f"_wmaudit_user_{hashlib.sha256(str(path.resolve()).encode()).hexdigest()[:12]}"
        if name in sys.modules:
            return sys.modules[name]
        folder = str(path.resolve().parent)
        if folder not in sys.path:
            sys.path.insert(0, folder)  # its sibling modules import, as pytest does for a rootdir conftest
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        sys.modules[name] = module
        try:
            with guarded():
                spec.loader.exec_module(module)  # type: ignore[union-attr]
        except (Exception, SystemExit) as exc:
            del sys.modules[name]
            raise AuditError(f"model spec: importing {path} failed ({type(exc).__name__}: {exc})") from exc
        return module
    try:
        with guarded():
            return _import_module(target)
    except ImportError as exc:
        as_file = f"{target.replace('.', '/')}.py:NAME"
        raise AuditError(f"model spec: cannot import {target!r} ({exc}); a module path resolves from sys.path and "
                         f"the working directory, or name its file: {as_file}") from exc
    except (Exception, SystemExit) as exc:
        raise AuditError(f"model spec: importing {target!r} failed ({type(exc).__name__}: {exc})") from exc


def _import_module(target: str) -> Any:
    """`importlib.import_module`, also from the working directory (as `file.py:NAME` resolves from it) when the
    module is not found elsewhere: `wmaudit` and pytest do not always put the working directory on sys.path."""
    try:
        return importlib.import_module(target)
    except ModuleNotFoundError as exc:
        top, here = target.split(".")[0], os.getcwd()
        if exc.name != top or here in sys.path or not (Path(top + ".py").is_file() or Path(top).is_dir()):
            raise
        sys.path.append(here)  # after everything installed: an installed package of the same name still wins
        return importlib.import_module(target)


def import_callable(target_spec: str, what: str) -> Any:
    """The object `name` of `module:name` or `file.py:name`."""
    target, _, name = target_spec.rpartition(":")
    if not target or not name:
        raise AuditError(f"{what} {target_spec!r}: expected module.path:{what} or path/to/file.py:{what}")
    found = getattr(_import_target(target), name, None)
    if not callable(found):
        raise AuditError(f"{what} {target_spec!r}: {target} has no callable {name!r}")
    return found


def _construct(factory: Any, spec: str, args: Mapping[str, Any]) -> Any:
    try:
        with guarded():
            return factory(**args)
    except TypeError as exc:
        if args:
            raise AuditError(f"model spec {spec!r}: the factory does not take {sorted(args)} ({exc})") from exc
        raise AuditError(f"model spec {spec!r}: the factory raised TypeError: {exc}") from exc
    except (Exception, SystemExit) as exc:
        raise AuditError(f"model spec {spec!r}: the factory raised {type(exc).__name__}: {exc}") from exc


def _load_code_model(spec: str, args: Mapping[str, Any], declared: Mapping[str, Any]) -> LoadedModel:
    model = _construct(import_callable(spec, "factory"), spec, args)
    return _from_object(model, spec, declared, f"model spec {spec!r}: the factory returned")


def _from_object(model: Any, spec: str, declared: Mapping[str, Any], what: str) -> LoadedModel:
    """A live model object: anything with `score(batch)`, or a torch module whose forward takes the Batch's arrays."""
    if not callable(getattr(model, "score", None)):
        model = exported.from_module(model, spec, declared) if callable(getattr(model, "forward", None)) else model
    if not callable(getattr(model, "score", None)):
        raise AuditError(f"{what} {type(model).__name__}, which has neither score(batch) nor "
                         "forward(obs0, goal, actions)")
    digest = getattr(model, "content_hash", None)  # None: its own weights or imports could change its scores
    return LoadedModel(model, spec, None if digest is None else str(digest))


def as_loaded(model: Any, spec: str | None = None, score_kind: str | None = None,
              tasks: Sequence[str] | None = None) -> LoadedModel:
    """What the library's entry points take as a model: a spec string (`load_model`), a LoadedModel, or a live
    object (a `torch.nn.Module` whose forward takes the Batch's arrays, or anything with `score(batch)`), with the
    declarations `score_kind` and `tasks` (see `load_model`)."""
    if isinstance(model, str | os.PathLike):
        return load_model(str(model), score_kind=score_kind, tasks=tasks)
    declared = _declarations(score_kind, tasks)
    if isinstance(model, LoadedModel):
        return _declare(model, declared)
    name = spec or f"{type(model).__module__}.{type(model).__qualname__}"
    loaded = _from_object(model, name, declared, "model: got")
    return _checked(_declare(loaded, declared))


def _declarations(score_kind: str | None, tasks: Sequence[str] | str | None) -> dict[str, Any]:
    """`score_kind` and `tasks` declared by the caller (`--world-model-score-kind`, `--world-model-tasks`)."""
    out: dict[str, Any] = {}
    if score_kind is not None:
        if score_kind not in SCORE_KINDS:
            raise AuditError(f"--world-model-score-kind {score_kind!r}: choose from {', '.join(SCORE_KINDS)}")
        out["score_kind"] = score_kind
    if tasks is not None:
        names = tuple(t.strip() for t in (tasks.split(",") if isinstance(tasks, str) else tasks) if str(t).strip())
        if not names or not all(isinstance(t, str) for t in names):
            raise AuditError(f"--world-model-tasks {tasks!r}: expected env ids, e.g. PushCube-v1,StackCube-v1")
        out["tasks"] = names
    return out


class Declared:
    """A model with `score_kind` and `tasks` declared from outside (options), every other attribute its own."""

    def __init__(self, model: Any, declared: Mapping[str, Any]):
        self._model, self._declared = model, dict(declared)

    def __getattr__(self, name: str) -> Any:
        if name.startswith("__") or name in ("_model", "_declared"):
            raise AttributeError(name)
        return self._declared[name] if name in self._declared else getattr(self._model, name)


def _declare(loaded: LoadedModel, declared: Mapping[str, Any]) -> LoadedModel:
    """The LoadedModel with the declarations applied; declared tasks key its cached scores (a task_index input
    counts them)."""
    if not declared:
        return loaded
    model = loaded.model
    if any(getattr(model, k, None) != v for k, v in declared.items()):
        model = Declared(model, declared)
    digest = loaded.content_hash
    if digest is not None and "tasks" in declared:
        digest = f"{digest}:tasks={','.join(declared['tasks'])}"
    return replace(loaded, model=model, content_hash=digest)


def _state_dict(path: Path) -> dict[str, Any]:
    """Tensors of a state-dict file (.safetensors, or .pt loaded with weights_only=True)."""
    import torch

    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        obj = torch.load(str(path), weights_only=True, map_location="cpu")
    except Exception as exc:
        raise AuditError(f"{path}: cannot read weights from it ({type(exc).__name__}: {exc}); nothing was "
                         "executed") from exc
    if isinstance(obj, dict) and isinstance(obj.get("state_dict"), dict):
        obj = obj["state_dict"]
    if not isinstance(obj, dict) or not all(isinstance(v, torch.Tensor) for v in obj.values()):
        raise AuditError(f"{path}: expected a state dict (names to tensors)")
    return obj


def _load_into_class(path: Path, spec: str, model_class: str, args: Mapping[str, Any],
                     declared: Mapping[str, Any]) -> LoadedModel:
    module = _construct(import_callable(model_class, "class"), spec, args)
    if not callable(getattr(module, "load_state_dict", None)):
        raise AuditError(f"{model_class}: not a torch module (it has no load_state_dict)")
    weights = _state_dict(path)
    try:
        with guarded():
            module.load_state_dict(weights)
    except (RuntimeError, KeyError, ValueError) as exc:
        raise AuditError(f"{path}: its weights do not fit {model_class} ({exc})") from exc
    except (Exception, SystemExit) as exc:
        raise AuditError(f"{model_class}: load_state_dict raised {type(exc).__name__}: {exc}") from exc
    model = exported.from_module(module, spec, declared)
    digest = getattr(module, "content_hash", None)  # the class's code is not in the file's hash: cache on request
    return LoadedModel(model, spec, None if digest is None else f"{sha256_file(path)}:{digest}")


def _load_file(path: Path, spec: str, model_class: str | None, args: Mapping[str, Any],
               declared: Mapping[str, Any]) -> LoadedModel:
    if not path.is_file():
        raise AuditError(f"model file {path}: no such file")
    if model_class is not None:
        return _load_into_class(path, spec, model_class, args, declared)
    if path.suffix == ".onnx":
        model: Any = exported.load_onnx(path, declared)
        return LoadedModel(model, spec, exported.onnx_content_hash(path))
    elif path.suffix == ".pt2":
        model = exported.load_exported_program(path, declared)
    elif path.suffix == ".ts" or exported.is_torchscript(path):
        model = exported.load_torchscript(path, declared)
    else:
        model = checkpoint.load(path)
    return LoadedModel(model, spec, sha256_file(path))


def load_model(spec: str, model_class: str | None = None, args: Mapping[str, Any] | None = None,
               timeout: float | None = None, score_kind: str | None = None,
               tasks: Sequence[str] | str | None = None) -> LoadedModel:
    """Resolve a model spec: a model file (.safetensors .pt .pth .ts .pt2 .onnx), `module:factory`,
    `file.py:factory` or `reference:<name>`.

    `model_class` (`module:Class` or `file.py:Class`) is the user's torch class that a state-dict file's weights
    are loaded into; `args` are keyword arguments for the factory or the class; `timeout` the seconds one scoring
    call may take (None: no limit). `score_kind` and `tasks` declare what the model's file or code does not (or
    replace what it does), for any kind of spec: no re-saving.

    A spec that runs the user's code (a factory, a class), or any spec given a `timeout`, is loaded and called in a
    child process (`isolated.IsolatedModel`): its exit, exec or hang is a broken model, never the end of the run.
    Factory arguments that are not plain JSON (live objects) keep it in this process.
    """
    args = dict(args or {})
    check_timeout(timeout)
    _declarations(score_kind, tasks)  # refused here, before a child starts
    if runs_user_code(spec, model_class) or timeout is not None:
        try:
            load = isolated.request(spec, model_class, args, score_kind, tasks)
        except (TypeError, ValueError):
            load = None  # arguments that are live objects cannot cross to a child
        if load is not None:
            model = isolated.IsolatedModel(load, timeout)
            return _checked(LoadedModel(model, spec, model.content_hash, timeout))
    return replace(load_here(spec, model_class, args, score_kind, tasks), timeout=timeout)


def runs_user_code(spec: str, model_class: str | None = None) -> bool:
    """Whether loading `spec` runs the user's Python code: a factory spec, or weights loaded into a user's class."""
    if model_class is not None:
        return True
    return ":" in spec and not spec.startswith("reference:") and Path(spec).suffix not in MODEL_FILE_SUFFIXES


def load_here(spec: str, model_class: str | None = None, args: Mapping[str, Any] | None = None,
              score_kind: str | None = None, tasks: Sequence[str] | str | None = None) -> LoadedModel:
    """`load_model` in this process, without a time limit (what the scoring child runs)."""
    args, declared = dict(args or {}), _declarations(score_kind, tasks)
    if spec.startswith("reference:"):
        path = checkpoint.reference_checkpoint(spec.split(":", 1)[1])
        loaded = LoadedModel(checkpoint.load(path), spec, sha256_file(path))
    elif Path(spec).suffix in MODEL_FILE_SUFFIXES:
        loaded = _load_file(Path(spec), spec, model_class, args, declared)
    elif ":" in spec:
        loaded = _load_code_model(spec, args, declared)
    else:
        raise AuditError(f"model spec {spec!r}: expected a model file ({', '.join(MODEL_FILE_SUFFIXES)}), "
                         "module:factory, file.py:factory or reference:<name>")
    return _checked(_declare(loaded, declared))


def _checked(loaded: LoadedModel) -> LoadedModel:
    """A model's own declarations are valid: its score kind and the image kinds it observes."""
    kind = getattr(loaded.model, "score_kind", "probability")
    if kind not in SCORE_KINDS:
        raise AuditError(f"model {loaded.spec}: score_kind {kind!r} is not one of {', '.join(SCORE_KINDS)}")
    _check_observes(loaded.spec, getattr(loaded.model, "observes", None))
    return loaded


def _check_observes(spec: str, observes: Any) -> None:
    """`observes` is absent, or a tuple or list of the image kinds a Batch can carry (`rgb`, `depth`)."""
    if observes is None:
        return
    if not isinstance(observes, tuple | list) or not set(observes) <= set(OBSERVATION_KINDS):
        raise AuditError(f"model {spec}: observes {observes!r} must be a tuple of {', '.join(OBSERVATION_KINDS)}")


def parse_model_args(pairs: Sequence[str]) -> dict[str, Any]:
    """`KEY=VALUE` strings as factory keyword arguments; a VALUE that parses as JSON is that value, else a string."""
    out: dict[str, Any] = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep or not key.isidentifier():
            raise AuditError(f"--world-model-arg {pair!r}: expected KEY=VALUE with KEY a Python name")
        try:
            out[key] = json.loads(value)
        except ValueError:
            out[key] = value
        except RecursionError:
            raise AuditError(f"--world-model-arg {key}=...: its JSON value is nested too deeply") from None
    return out


@dataclass(frozen=True)
class ModelSpec:
    """What names a model, as plain values an executor can ship to a worker: the spec, a class, arguments."""

    spec: str
    model_class: str | None = None
    args: tuple[tuple[str, Any], ...] = ()
    timeout: float | None = None  # seconds one scoring call may take
    score_kind: str | None = None  # declared from outside (`--world-model-score-kind`); None: the model's own
    tasks: tuple[str, ...] | None = None  # declared from outside (`--world-model-tasks`); None: the model's own

    def load(self) -> LoadedModel:
        return load_model(self.spec, self.model_class, dict(self.args), self.timeout, self.score_kind, self.tasks)
