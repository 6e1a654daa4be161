"""Running a model's own code (its import, its factory, its scoring): a call to `os._exit` is an exception there, not a
silent end of the process, and a scoring call can be given a time limit.

`os._exit(0)` ends a process at once with status 0 and without a word, so an audit that let it through would look
like one that passed. Inside `guarded()` it raises `ExitCalled` (a SystemExit) instead, and the caller reports a
broken model. A forked child of the model still exits as it asks. The time limit is SIGALRM, so it stops Python code
(a loop, a sleep, a wait) in the main thread; native code that never returns to Python is stopped when it does.
"""

from __future__ import annotations

import math
import os
import posix
import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from worldmodel_audit.defaults import MAX_SCORING_TIMEOUT
from worldmodel_audit.errors import AuditError

_REAL_EXIT = os._exit
_LOCK = threading.Lock()
_state = {"depth": 0, "pid": 0, "timer": False}


class ExitCalled(SystemExit):
    """User code called os._exit inside `guarded()`."""


class TimedOut(Exception):
    """User code did not return within the time limit of `guarded(timeout)`."""


def check_timeout(timeout: float | None, what: str = "--timeout") -> float | None:
    """A time limit is None (off) or a finite number of seconds above 0 and at most MAX_SCORING_TIMEOUT."""
    if timeout is not None and not (isinstance(timeout, int | float) and math.isfinite(timeout)
                                    and 0 < timeout <= MAX_SCORING_TIMEOUT):
        raise AuditError(f"{what} must be a finite number of seconds above 0 and at most {MAX_SCORING_TIMEOUT:g} "
                         f"(a week; leave it out for no limit), got {timeout!r}")
    return timeout


def _refuse_exit(code: int = 0) -> Any:
    if os.getpid() != _state["pid"]:
        _REAL_EXIT(code)  # a child the model forked exits as it asked
    raise ExitCalled(f"os._exit({code}) was called (a model may not end the process)")


def _alarm(signum: int, frame: Any) -> None:
    raise TimedOut


@contextmanager
def _exit_refused() -> Iterator[None]:
    with _LOCK:
        _state["depth"] += 1
        if _state["depth"] == 1:
            _state["pid"] = os.getpid()
            os._exit = posix._exit = _refuse_exit
    try:
        yield
    finally:
        with _LOCK:
            _state["depth"] -= 1
            if _state["depth"] == 0:
                os._exit = posix._exit = _REAL_EXIT


@contextmanager
def _time_limit(timeout: float | None) -> Iterator[None]:
    if timeout is None or _state["timer"]:  # off, or an outer call's limit already runs
        yield
        return
    if threading.current_thread() is not threading.main_thread():
        raise AuditError("--timeout needs the scoring to run in the main thread of its process")
    previous = signal.signal(signal.SIGALRM, _alarm)
    _state["timer"] = True
    signal.setitimer(signal.ITIMER_REAL, timeout, timeout)  # again every `timeout`, should user code catch it
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        _state["timer"] = False
        signal.signal(signal.SIGALRM, previous)


@contextmanager
def guarded(timeout: float | None = None) -> Iterator[None]:
    """Run user code with os._exit refused (raising ExitCalled) and, with `timeout`, SIGALRM raising TimedOut after
    that many seconds."""
    with _exit_refused(), _time_limit(timeout):
        yield
