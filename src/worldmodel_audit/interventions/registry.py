"""Operator lookup: the built-in operators plus any registered through the `worldmodel_audit.operators` entry points."""

from __future__ import annotations

from functools import cache

from worldmodel_audit.core.entrypoints import load_plugins, lookup
from worldmodel_audit.interventions.operators import BUILTIN_OPERATORS, Operator

ENTRY_POINT_GROUP = "worldmodel_audit.operators"


@cache
def all_operators() -> dict[str, Operator]:
    """Every known operator by name: the built-ins, then those registered under `worldmodel_audit.operators`
    (an entry point names an Operator or a sequence of them)."""
    return load_plugins(ENTRY_POINT_GROUP, Operator, lambda op: op.name, BUILTIN_OPERATORS)


def get_operator(name: str) -> Operator:
    """The operator called `name`, or a clear error listing the known ones."""
    return lookup(all_operators(), name, "operator")
