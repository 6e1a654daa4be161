"""Architectures a checkpoint may name. A checkpoint's config picks one of these; it never names code."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from typing import Any

from worldmodel_audit.core.entrypoints import load_plugins


def _mlp(config: dict[str, Any]) -> Any:
    from worldmodel_audit.models.mlp import build

    return build(config)


def _gru(config: dict[str, Any]) -> Any:
    from worldmodel_audit.models.gru import build

    return build(config)


def _rssm_lite(config: dict[str, Any]) -> Any:
    from worldmodel_audit.models.rssm import build

    return build(config)


@dataclass(frozen=True)
class Architecture:
    """A named model builder, `build(config) -> model`; plug-ins add more under `worldmodel_audit.architectures`."""

    name: str
    build: Callable[[dict[str, Any]], Any]


BUILTIN_ARCHITECTURES = (Architecture("mlp", _mlp), Architecture("gru", _gru), Architecture("rssm-lite", _rssm_lite))
ENTRY_POINT_GROUP = "worldmodel_audit.architectures"


@cache
def all_architectures() -> dict[str, Callable[[dict[str, Any]], Any]]:
    """Every architecture a checkpoint's config may name, by name: built-ins, then entry points."""
    found = load_plugins(ENTRY_POINT_GROUP, Architecture, lambda a: a.name, BUILTIN_ARCHITECTURES)
    return {name: a.build for name, a in found.items()}
