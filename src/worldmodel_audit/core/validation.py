"""Structure checks at the boundary: a JSON document against its JSON Schema, reported as one readable line."""

from __future__ import annotations

import difflib
from collections.abc import Iterable
from typing import Any

from jsonschema import Draft202012Validator

from worldmodel_audit.core.defaults import MAX_SEED
from worldmodel_audit.core.errors import AuditError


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


def did_you_mean(name: str, choices: Iterable[str]) -> str:
    """`; did you mean X?` for the closest of `choices` to a misspelled `name`, else empty."""
    close = difflib.get_close_matches(name, list(choices), n=1)
    return f"; did you mean {close[0]}?" if close else ""


def check_choice(name: str, choices: Iterable[str], what: str) -> str:
    """`name` when it is one of `choices`; otherwise an AuditError naming it, the closest choice and every choice."""
    choices = list(choices)
    if name not in choices:
        raise AuditError(f"unknown {what} {name!r}{did_you_mean(name, choices)}; known: {', '.join(choices)}")
    return name


def name_list(text: str, what: str, choices: str) -> list[str]:
    """The names of a comma-separated option (`--planner cem,mppi`); one naming none is an AuditError that says
    what it takes (`choices`): an empty list would run nothing and pass."""
    names = [part.strip() for part in text.split(",") if part.strip()]
    if not names:
        raise AuditError(f"{what} {text!r} names none: give one or more (comma-separated) of {choices}")
    return names
