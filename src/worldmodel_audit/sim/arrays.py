"""ManiSkill's outputs as numpy: tensors and per-env flags as arrays and bools, its nested state dicts flattened,
an attribute path resolved, and the float32 values a few ulps around a value (pure: no ManiSkill import)."""

from __future__ import annotations

from typing import Any

import numpy as np


def to_numpy(x: Any) -> np.ndarray:
    """A tensor (on any device), array or scalar as a numpy array."""
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def flags(x: Any, n: int) -> list[bool]:
    """The first `n` entries of a per-env boolean (tensor, array or scalar) as Python bools."""
    flat = to_numpy(x).reshape(-1)
    return [bool(v) for v in (flat[:n] if flat.size > 1 else np.repeat(flat, n))]


def flatten_state_dict(state: dict, prefix: str = "") -> dict[str, np.ndarray]:
    """ManiSkill's nested state dict as flat "actors/cube" -> [num_envs, ...] float32 arrays."""
    out: dict[str, np.ndarray] = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(flatten_state_dict(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = to_numpy(value).astype(np.float32)
    return out


def named_leaves(d: dict, prefix: str = "") -> list[tuple[str, Any]]:
    """The leaves of a nested dict in order, each named by its slash-separated key path."""
    out = []
    for key, value in d.items():
        out += named_leaves(value, f"{prefix}{key}/") if isinstance(value, dict) else [(f"{prefix}{key}", value)]
    return out


def attr_path(obj: Any, path: str) -> Any:
    """`obj.a.b` for the dotted `path` `a.b`."""
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


def ulp_neighbours(x: np.ndarray, k: int) -> np.ndarray:
    """x and the float32 values up to k ulps below and above it, elementwise: [2k + 1, *x.shape]."""
    down, up = [x], [x]
    for _ in range(k):
        down.append(np.nextafter(down[-1], np.float32(-np.inf)))
        up.append(np.nextafter(up[-1], np.float32(np.inf)))
    return np.stack([*down[::-1], *up[1:]])
