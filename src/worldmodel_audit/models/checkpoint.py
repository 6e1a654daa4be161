"""The checkpoint format: safetensors weights plus a JSON config naming an architecture from our registry.

Nothing in a checkpoint can name code to run: the architecture is looked up in `registry.all_architectures()`
(built-ins and entry points).
A `.pt` file is read only with `torch.load(weights_only=True)` after its pickle has been scanned for globals
(without executing it); one that needs anything beyond tensors and plain containers is refused.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import atomic_path
from worldmodel_audit.models.registry import all_architectures

SUFFIXES = (".safetensors", ".pt", ".pth")
WEIGHTS_ONLY_HINT = ("this file holds only weights: pass the class they belong to with "
                     "--world-model-class my_pkg.models:MyWorldModel (or path/to/file.py:MyWorldModel), or write "
                     "path/to/file.py:factory returning a model (template: docs/how-to/model-formats.md, "
                     "'Your own code: a factory')")
PICKLED_MODEL_HINT = ("save model.state_dict() and pass --world-model-class, or export the model with "
                      "torch.jit.save, torch.export.save or torch.onnx.export")
METADATA_KEY = "worldmodel_audit"
FORMAT_VERSION = 1
REFERENCE_DIR = Path(__file__).parent / "reference"


def save(path: str | os.PathLike, architecture: str, config: dict[str, Any], state_dict: dict[str, Any]) -> Path:
    """Write weights + config atomically (temp file, then rename)."""
    from safetensors.torch import save_file

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = json.dumps({"format": FORMAT_VERSION, "architecture": architecture, "config": config}, sort_keys=True)
    with atomic_path(path) as tmp:
        save_file({k: v.detach().contiguous() for k, v in state_dict.items()}, str(tmp), metadata={METADATA_KEY: meta})
    return path


def _non_finite(config: Any) -> Any:
    """The first number in a config (at any depth) that is not finite, else None (walked without recursion)."""
    stack = [config]
    while stack:
        item = stack.pop()
        if isinstance(item, float) and not math.isfinite(item):
            return item
        if isinstance(item, dict):
            stack += item.values()
        elif isinstance(item, list | tuple):
            stack += item
    return None


def _build(path: Path, header: dict[str, Any], state_dict: dict[str, Any]) -> Any:
    if not isinstance(header, dict) or header.get("format") != FORMAT_VERSION:
        raise AuditError(f"checkpoint {path}: not a worldmodel-audit checkpoint (format {FORMAT_VERSION} expected)")
    name, config = header.get("architecture"), header.get("config") or {}
    if not isinstance(config, dict):
        raise AuditError(f"checkpoint {path}: its config must be a JSON object, not {type(config).__name__}")
    bad = _non_finite(config)
    if bad is not None:
        raise AuditError(f"checkpoint {path}: its config holds {bad}, not a finite number")
    architectures = all_architectures()
    if not isinstance(name, str) or name not in architectures:
        raise AuditError(f"checkpoint {path}: unknown architecture {name!r}; known: {', '.join(architectures)}")
    try:
        model = architectures[name](config)
        model.load_state_dict(state_dict)
    except (KeyError, TypeError, ValueError, RuntimeError, AttributeError, IndexError, RecursionError, OverflowError,
            MemoryError) as exc:
        raise AuditError(f"checkpoint {path}: weights do not fit architecture {name!r} ({exc})") from exc
    return model


def _load_safetensors(path: Path) -> Any:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118 (safe_open has no __iter__)
    except Exception as exc:  # safetensors raises its own error types for bad headers
        raise AuditError(f"checkpoint {path}: not a valid safetensors file ({exc})") from exc
    if METADATA_KEY not in meta:
        raise AuditError(f"{path}: no {METADATA_KEY!r} config in its metadata; {WEIGHTS_ONLY_HINT}")
    try:
        header = json.loads(meta[METADATA_KEY])
    except (json.JSONDecodeError, RecursionError) as exc:
        raise AuditError(f"checkpoint {path}: its config is not valid JSON ({exc})") from exc
    return _build(path, header, state)


def _load_pt(path: Path) -> Any:
    import pickle

    import torch
    from torch.serialization import get_unsafe_globals_in_checkpoint

    try:
        unsafe = get_unsafe_globals_in_checkpoint(str(path))
    except Exception as exc:
        raise AuditError(f"checkpoint {path}: not a torch zip checkpoint, refusing to unpickle it ({exc})") from exc
    if unsafe:
        raise AuditError(f"{path}: refused, its pickle needs globals beyond tensors and plain data: "
                         f"{', '.join(sorted(unsafe))} (nothing was executed); {PICKLED_MODEL_HINT}")
    try:
        obj = torch.load(str(path), weights_only=True, map_location="cpu")
    except (pickle.UnpicklingError, RuntimeError, ValueError) as exc:
        raise AuditError(f"checkpoint {path}: refused by torch.load(weights_only=True) ({exc})") from exc
    if isinstance(obj, dict) and "format" not in obj:
        raise AuditError(f"{path}: {WEIGHTS_ONLY_HINT}")
    if not isinstance(obj, dict) or not isinstance(obj.get("state_dict"), dict):
        raise AuditError(f"checkpoint {path}: expected a dict with 'format', 'architecture', 'config', 'state_dict'")
    return _build(path, {k: v for k, v in obj.items() if k != "state_dict"}, obj["state_dict"])


def load(path: str | os.PathLike) -> Any:
    """Load a checkpoint into a WorldModel; every failure is one AuditError naming the file."""
    path = Path(path)
    if not path.is_file():
        raise AuditError(f"checkpoint {path}: no such file")
    return _load_safetensors(path) if path.suffix == ".safetensors" else _load_pt(path)


def reference_checkpoint(name: str) -> Path:
    """The shipped checkpoint `reference:<name>`."""
    path = REFERENCE_DIR / f"{name}.safetensors"
    if not path.is_file():
        known = sorted(p.stem for p in REFERENCE_DIR.glob("*.safetensors")) if REFERENCE_DIR.is_dir() else []
        raise AuditError(f"no reference model {name!r}; shipped: {', '.join(known) or 'none yet'}")
    return path
