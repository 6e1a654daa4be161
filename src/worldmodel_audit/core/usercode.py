"""Running a model's own code (its import, its factory, its scoring): in a child process the parent watches, or in
this process with a call to `os._exit` turned into an exception and SIGALRM as the time limit.

`os._exit(0)` ends a process at once with status 0 and without a word, so an audit that let it through would look
like one that passed; so would `os.execv` into another program, or `_exit` called through ctypes. A model loaded
from a spec runs in a `Child` (`models.isolated`): its exit, exec or hang ends the child, and the parent, which holds
the verdict, sees the pipe close or the time limit pass (it kills the child) and reports a broken model. The
messages between them are a JSON header and raw arrays of plain numeric dtypes: nothing is ever unpickled.

Code that runs in this process (a live model object, a planner factory) runs inside `guarded()`: `os._exit` raises
`ExitCalled` (a SystemExit) instead, and the time limit is SIGALRM, so it stops Python code (a loop, a sleep, a
wait) in the main thread; native code that never returns to Python is stopped when it does.
"""

from __future__ import annotations

import json
import math
import os
import posix
import select
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager, suppress
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import MAX_SCORING_TIMEOUT
from worldmodel_audit.core.errors import AuditError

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


# ---- a child process that runs user code, watched by its parent --------------------------------------------------

MAGIC = b"WMA1"
MAX_HEADER = 1 << 20  # bytes of one message's JSON header
ARRAY_DTYPES = frozenset({"<f4", "<f8", "<i8", "<i4", "<i2", "|u1", "|b1"})  # what an array in a message may be
POLL_S = 0.2  # how often a parent waiting for its child looks whether the child still lives
Arrays = Mapping[str, np.ndarray]


class ChildGone(Exception):
    """The child process ended, exec'd another program, or broke the message format (why is the message)."""


def encode(header: Mapping[str, Any], arrays: Arrays) -> bytes:
    """One message: MAGIC, the JSON header's length (8 bytes), the header (with each array's dtype and shape), the
    arrays' raw bytes."""
    plain = {name: np.ascontiguousarray(a) for name, a in arrays.items()}
    doc = {**header, "arrays": [[name, a.dtype.str, list(a.shape)] for name, a in plain.items()]}
    text = json.dumps(doc, allow_nan=False).encode()
    return b"".join([MAGIC, len(text).to_bytes(8, "little"), text, *(a.tobytes() for a in plain.values())])


def _array_specs(doc: Any) -> list[tuple[str, np.dtype, tuple[int, ...]]]:
    """The (name, dtype, shape) of each array a header announces; anything but plain numeric arrays is refused."""
    if not isinstance(doc, dict) or not isinstance(doc.get("arrays"), list):
        raise ChildGone("a message without its array list")
    specs = []
    for entry in doc["arrays"]:
        if not (isinstance(entry, list) and len(entry) == 3 and isinstance(entry[0], str) and entry[1] in ARRAY_DTYPES
                and isinstance(entry[2], list) and all(type(d) is int and d >= 0 for d in entry[2])):
            raise ChildGone(f"a malformed array entry {str(entry)[:80]}")
        specs.append((entry[0], np.dtype(entry[1]), tuple(entry[2])))
    return specs


def read_message(fd: int, deadline: float | None = None, alive: Callable[[], bool] | None = None,
                 limit: int | None = None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """One message from `fd`: its header and arrays. TimedOut past `deadline` (time.monotonic); ChildGone when the
    pipe closes, `alive()` turns False while nothing arrives, the format breaks, or the arrays would exceed `limit`
    bytes."""
    head = _read_exact(fd, len(MAGIC) + 8, deadline, alive)
    size = int.from_bytes(head[len(MAGIC):], "little")
    if head[:len(MAGIC)] != MAGIC or size > MAX_HEADER:
        raise ChildGone("a message that is not in the scoring protocol")
    try:
        doc = json.loads(_read_exact(fd, size, deadline, alive))
    except (ValueError, RecursionError) as exc:
        raise ChildGone(f"a message header that is not JSON ({exc})") from None
    specs = _array_specs(doc)
    sizes = [dtype.itemsize * math.prod(shape) for _, dtype, shape in specs]
    if limit is not None and sum(sizes) > limit:
        raise ChildGone(f"a message of {sum(sizes)} bytes, more than the {limit} expected")
    arrays = {name: np.frombuffer(_read_exact(fd, n, deadline, alive), dtype).reshape(shape).copy()
              for (name, dtype, shape), n in zip(specs, sizes, strict=True)}
    return {k: v for k, v in doc.items() if k != "arrays"}, arrays


def _wait(fd: int, writing: bool, deadline: float | None, alive: Callable[[], bool] | None) -> None:
    """Return once `fd` is ready; TimedOut past the deadline, ChildGone when `alive()` turns False meanwhile."""
    poller = select.poll()
    poller.register(fd, select.POLLOUT if writing else select.POLLIN)
    while True:
        left = None if deadline is None else deadline - time.monotonic()
        if left is not None and left <= 0:
            raise TimedOut
        if poller.poll(1000 * (POLL_S if left is None else min(left, POLL_S))):
            return  # ready, or the other end closed (the read or write that follows says which)
        if alive is not None and not alive():
            raise ChildGone("it ended")


def _read_exact(fd: int, n: int, deadline: float | None, alive: Callable[[], bool] | None) -> bytes:
    buf = bytearray()
    while len(buf) < n:
        _wait(fd, False, deadline, alive)
        chunk = os.read(fd, min(n - len(buf), 1 << 22))
        if not chunk:
            raise ChildGone("it closed its end of the pipe")
        buf += chunk
    return bytes(buf)


def write_message(fd: int, data: bytes, deadline: float | None = None,
                  alive: Callable[[], bool] | None = None) -> None:
    """Write one encoded message to a non-blocking `fd` (TimedOut past `deadline`, ChildGone when the reader is
    gone); to a blocking one, all of it at once."""
    view = memoryview(data)
    while view:
        if not os.get_blocking(fd):
            _wait(fd, True, deadline, alive)
        try:
            view = view[os.write(fd, view):]
        except BlockingIOError:
            continue
        except (BrokenPipeError, OSError) as exc:
            raise ChildGone(f"it closed its end of the pipe ({type(exc).__name__})") from None


BOOT = ("import json, sys\nsys.path[:] = json.loads(sys.argv[1])\nfrom importlib import import_module\n"
        "import_module(sys.argv[2]).serve(int(sys.argv[3]), int(sys.argv[4]))\n")


class Child:
    """A child process running `module.serve(request_fd, reply_fd)`, with this process's sys.path; `call` sends one
    message and waits for the reply. A call that fails in any way (the child gone, the time limit passed, Ctrl-C)
    kills the child, and every later call raises ChildGone with the first reason."""

    def __init__(self, module: str):
        req_r, self._req = os.pipe()
        self._rep, rep_w = os.pipe()
        try:
            path = json.dumps([str(p) for p in sys.path])
            self._proc = subprocess.Popen([sys.executable, "-c", BOOT, path, module, str(req_r), str(rep_w)],
                                          pass_fds=(req_r, rep_w), stdin=subprocess.DEVNULL)
        finally:
            os.close(req_r)
            os.close(rep_w)
        os.set_blocking(self._req, False)
        self.pid, self._owner = self._proc.pid, os.getpid()
        self.dead: str | None = None

    def alive(self) -> bool:
        return self._proc.poll() is None

    def call(self, header: Mapping[str, Any], arrays: Arrays, timeout: float | None = None,
             limit: int | None = None) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """The child's reply to one message, within `timeout` seconds (None: no limit) and `limit` array bytes."""
        if self.dead is not None:
            raise ChildGone(self.dead)
        deadline = None if timeout is None else time.monotonic() + timeout
        try:
            write_message(self._req, encode(header, arrays), deadline, self.alive)
            return read_message(self._rep, deadline, self.alive, limit)
        except ChildGone as exc:
            self.dead = f"{exc}; {self.close()}"
            raise ChildGone(self.dead) from None
        except BaseException:
            self.dead = f"a call did not finish; {self.close()}"
            raise

    def close(self) -> str:
        """End the child (closing its pipes, then killing it) and say how it ended."""
        for fd in (self._req, self._rep):
            if fd >= 0:
                with suppress(OSError):
                    os.close(fd)
        self._req = self._rep = -1
        if os.getpid() != self._owner:  # a forked copy of this process: the child is its parent's
            return "it belongs to another process"
        try:
            code = self._proc.wait(0.5)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            code = self._proc.wait()
        return f"its process ended with status {code}" if code >= 0 else f"its process was killed (signal {-code})"


def serve_forever(request_fd: int, reply_fd: int, answer: Callable[[dict[str, Any], dict[str, np.ndarray]],
                                                                  tuple[Mapping[str, Any], Arrays]]) -> None:
    """The child's side: read each message, write `answer`'s reply, until the parent closes the pipe. The pipes
    close on exec and Ctrl-C is the parent's to handle."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for fd in (request_fd, reply_fd):
        os.set_inheritable(fd, False)
    while True:
        try:
            header, arrays = read_message(request_fd)
            write_message(reply_fd, encode(*answer(header, arrays)))
        except ChildGone:  # the parent closed its pipe (it is done, or gone)
            return
