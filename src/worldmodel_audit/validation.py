"""Structure checks at the boundary: a JSON document against its JSON Schema, reported as one readable line."""

from __future__ import annotations

from typing import Any

from jsonschema import Draft202012Validator

from worldmodel_audit.defaults import MAX_SEED
from worldmodel_audit.errors import AuditError


def _where(path: Any) -> str:
    return "$" + "".join(f"[{p}]" if isinstance(p, int) else f".{p}" for p in path)


def check_document(doc: Any, schema: dict[str, Any], source: str, error: type[AuditError] = AuditError) -> None:
    """Raise `error` naming `source` and the first offending field when `doc` does not match `schema`."""
    try:
        problems = sorted(Draft202012Validator(schema).iter_errors(doc),
                          key=lambda e: (len(e.absolute_path), e.message))
    except RecursionError:
        raise error(f"{source}: nested too deeply to check") from None
    if problems:
        first = problems[0]
        raise error(f"{source}: malformed at {_where(first.absolute_path)}: {first.message}")


def check_seed(seed: Any, what: str = "--seed") -> None:
    """A seed is an integer in [0, MAX_SEED] (numpy and the simulator take 32 bits)."""
    if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= MAX_SEED:
        raise AuditError(f"{what} must be an integer from 0 to {MAX_SEED} (2**32 - 1), got {seed!r}")
