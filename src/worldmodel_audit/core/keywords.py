"""Keyword names of the public API: a renamed keyword's former name keeps working for one release, with a warning."""

from __future__ import annotations

import functools
import inspect
import warnings
from collections.abc import Callable
from typing import Any, TypeVar

from worldmodel_audit.core.errors import AuditError

F = TypeVar("F", bound=Callable[..., Any])


def keywords(function: Callable[..., Any]) -> list[str]:
    """The keyword arguments `function` takes, in order."""
    return [name for name, p in inspect.signature(function).parameters.items()
            if p.kind in (p.POSITIONAL_OR_KEYWORD, p.KEYWORD_ONLY)]


def renamed(**former: str) -> Callable[[F], F]:
    """Let a function take its keywords' former names (`aset="audit_set"`) for one release, each with a
    DeprecationWarning naming the new one; a keyword it does not take is a TypeError that lists the ones it does."""
    def wrap(function: F) -> F:
        accepted = keywords(function)
        missing = sorted(set(former.values()) - set(accepted))
        assert not missing, f"{function.__name__} has no keyword {missing}"
        position = {name: i for i, (name, p) in enumerate(inspect.signature(function).parameters.items())
                    if p.kind == p.POSITIONAL_OR_KEYWORD}

        @functools.wraps(function)
        def call(*args: Any, **kwargs: Any) -> Any:
            for old in [k for k in kwargs if k in former]:
                new = former[old]
                if new in kwargs or position.get(new, len(args)) < len(args):  # the new name given too
                    raise AuditError(f"{function.__name__}(): {old}= is the former name of {new}=; give {new}= alone")
                warnings.warn(f"{function.__name__}({old}=...) is deprecated, use {new}=... ({old}= goes in the next "
                              "release)", DeprecationWarning, stacklevel=2)
                kwargs[new] = kwargs.pop(old)
            unknown = [k for k in kwargs if k not in accepted]
            if unknown:
                raise TypeError(f"{function.__name__}() got an unexpected keyword argument {unknown[0]!r}; it takes "
                                f"{', '.join(accepted)}")
            return function(*args, **kwargs)

        return call  # type: ignore[return-value]
    return wrap
