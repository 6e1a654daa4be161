"""Architectures a checkpoint may name. A checkpoint's config picks one of these; it never names code."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any


def _mlp(config: dict[str, Any]) -> Any:
    from worldmodel_audit.models.mlp import build

    return build(config)


def _gru(config: dict[str, Any]) -> Any:
    from worldmodel_audit.models.gru import build

    return build(config)


def _rssm_lite(config: dict[str, Any]) -> Any:
    from worldmodel_audit.models.rssm import build

    return build(config)


ARCHITECTURES: dict[str, Callable[[dict[str, Any]], Any]] = {"mlp": _mlp, "gru": _gru, "rssm-lite": _rssm_lite}
