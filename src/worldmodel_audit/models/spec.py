"""Model specs: resolve what a user passes as `--world-model` into a LoadedModel, executing no code from files.

A model spec is one of:
  * a checkpoint file: `*.safetensors` (weights + a JSON config naming an architecture from the project's
    own registry) or `*.pt` (loaded only with `torch.load(weights_only=True)`, only when it holds tensors and
    plain config: anything needing other globals is refused, listing them, without executing anything);
  * `module.path:factory` or `path/to/file.py:factory`: user code whose factory returns a WorldModel;
  * `reference:<name>`: a model shipped with the package.
"""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import os
import sys
from pathlib import Path
from typing import Any

from worldmodel_audit.errors import AuditError
from worldmodel_audit.fileio import sha256_file
from worldmodel_audit.models import checkpoint
from worldmodel_audit.models.protocol import LoadedModel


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
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)  # type: ignore[arg-type]
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)  # type: ignore[union-attr]
        except (Exception, SystemExit) as exc:
            del sys.modules[name]
            raise AuditError(f"model spec: importing {path} failed ({type(exc).__name__}: {exc})") from exc
        return module
    try:
        return importlib.import_module(target)
    except ImportError as exc:
        raise AuditError(f"model spec: cannot import {target!r} ({exc})") from exc
    except (Exception, SystemExit) as exc:
        raise AuditError(f"model spec: importing {target!r} failed ({type(exc).__name__}: {exc})") from exc


def _load_code_model(spec: str) -> LoadedModel:
    target, _, factory_name = spec.rpartition(":")
    module = _import_target(target)
    factory = getattr(module, factory_name, None)
    if not callable(factory):
        raise AuditError(f"model spec {spec!r}: {target} has no callable {factory_name!r}")
    try:
        model = factory()
    except (Exception, SystemExit) as exc:
        raise AuditError(f"model spec {spec!r}: the factory raised {type(exc).__name__}: {exc}") from exc
    if not callable(getattr(model, "score", None)):
        raise AuditError(f"model spec {spec!r}: the factory returned {type(model).__name__}, which has no score()")
    digest = getattr(model, "content_hash", None)  # None: its own weights or imports could change its scores
    return LoadedModel(model, spec, None if digest is None else str(digest))


def load_model(spec: str) -> LoadedModel:
    """Resolve a model spec (checkpoint file, `module:factory`, `file.py:factory`, `reference:<name>`)."""
    if spec.startswith("reference:"):
        path = checkpoint.reference_checkpoint(spec.split(":", 1)[1])
        return LoadedModel(checkpoint.load(path), spec, sha256_file(path))
    path = Path(spec)
    if path.suffix in checkpoint.SUFFIXES:
        if not path.is_file():
            raise AuditError(f"checkpoint {path}: no such file")
        return LoadedModel(checkpoint.load(path), spec, sha256_file(path))
    if ":" in spec:
        return _load_code_model(spec)
    raise AuditError(f"model spec {spec!r}: expected a .safetensors/.pt file, module:factory, file.py:factory "
                     "or reference:<name>")
