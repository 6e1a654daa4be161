"""Plug-ins: objects registered by installed distributions under an entry-point group, with one duplicate policy."""

from __future__ import annotations

from collections.abc import Callable, Iterable, Mapping
from importlib.metadata import entry_points
from typing import Any, TypeVar

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.validation import check_choice

T = TypeVar("T")
BUILTIN = "worldmodel-audit (built in)"


def _distribution(ep: Any) -> str:
    dist = getattr(ep, "dist", None)
    return f"{dist.name} (entry point {ep.name!r})" if dist is not None else f"entry point {ep.name!r}"


def load_plugins(group: str, kind: type[T], key: Callable[[T], str], builtins: Iterable[T] = ()) -> dict[str, T]:
    """Built-ins, then every object registered under `group` (an entry point names one object or a sequence).

    A name registered twice is an error naming both distributions; anything that is not a `kind` is refused.
    """
    found: dict[str, T] = {}
    origin: dict[str, str] = {}
    for obj in builtins:
        found[key(obj)], origin[key(obj)] = obj, BUILTIN
    for ep in entry_points(group=group):
        loaded = ep.load()
        for obj in (loaded if isinstance(loaded, (list, tuple)) else (loaded,)):
            if not isinstance(obj, kind):
                raise AuditError(f"{_distribution(ep)} in {group} is not a worldmodel_audit {kind.__name__}")
            name = key(obj)
            if name in found and found[name] is not obj:
                raise AuditError(f"{kind.__name__.lower()} {name!r} is registered twice: by {origin[name]} and by "
                                 f"{_distribution(ep)}; uninstall one of them")
            found[name], origin[name] = obj, _distribution(ep)
    return found


def lookup(registry: Mapping[str, T], name: str, what: str) -> T:
    """`registry[name]`, or an AuditError naming the closest and every known name."""
    return registry[check_choice(name, registry, what)]
