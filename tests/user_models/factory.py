"""An adapter a user writes: `factory.py:make --world-model-arg checkpoint=PATH`, importing its sibling module."""

from __future__ import annotations

import torch
from tiny_wm import TinyWorldModel  # a sibling module: the spec file's folder is importable


def make(checkpoint: str, hidden: int = 16) -> TinyWorldModel:
    model = TinyWorldModel(hidden)
    model.load_state_dict(torch.load(checkpoint, weights_only=True))
    return model
