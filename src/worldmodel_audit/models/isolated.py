"""A model loaded and called in a child process (`usercode.Child`): its exit, exec or hang ends the child, and this
process, which holds the verdict, reports a broken model. Only plain arrays and JSON cross the pipe."""

from __future__ import annotations

import os
import threading
import weakref
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError, ModelError
from worldmodel_audit.core.usercode import Child, ChildGone
from worldmodel_audit.models.protocol import Batch

SERVER = "worldmodel_audit.models.child"  # the module whose serve() the child runs
BATCH_ARRAYS = ("seeds", "obs0", "goal", "actions", "rgb0", "depth0")


class Raised(Exception):
    """The model's own code raised in the child; `kind` is the name of its exception's type."""

    def __init__(self, kind: str, message: str):
        super().__init__(message)
        self.kind = kind


def batch_arrays(batch: Batch) -> dict[str, np.ndarray]:
    """The arrays of a Batch that a message carries (the images only where it has them)."""
    return {name: getattr(batch, name) for name in BATCH_ARRAYS if getattr(batch, name) is not None}


def request(spec: str, model_class: str | None, args: Mapping[str, Any], score_kind: str | None,
            tasks: Sequence[str] | str | None) -> dict[str, Any]:
    """The load message for a spec; ValueError where the arguments are not plain JSON (live objects)."""
    import json

    doc = {"spec": spec, "model_class": model_class, "args": dict(args), "score_kind": score_kind,
           "tasks": tasks if tasks is None or isinstance(tasks, str) else list(tasks)}
    json.dumps(doc, allow_nan=False)
    return doc


class IsolatedModel:
    """A WorldModel whose code runs in a child process; `scores` and `scores_and_grads` take a time limit the
    parent enforces (it kills the child). Its declarations (`tasks`, `observes`, ...) are what the child read."""

    isolated = True

    def __init__(self, load: Mapping[str, Any], timeout: float | None = None):
        self._load, self.spec, self.timeout = dict(load), str(load["spec"]), timeout
        self._lock = threading.Lock()
        self._attributes(self._start())

    def _start(self) -> dict[str, Any]:
        """Start a child and load the model in it; its declarations."""
        child = Child(SERVER)
        try:
            header, _ = child.call({"op": "load", **self._load}, {}, None, limit=0)
        except ChildGone as exc:
            raise ModelError(f"model {self.spec}: {exc}, while loading it (a model may not end its process)") from None
        if "error" in header:
            child.close()
            raise AuditError(str(header["error"]))
        self._child, self._pid = child, os.getpid()
        weakref.finalize(self, child.close)
        return header

    def _attributes(self, doc: Mapping[str, Any]) -> None:
        def field(name: str, kinds: tuple[type, ...]) -> Any:
            value = doc.get(name)
            if not isinstance(value, kinds):
                raise ModelError(f"model {self.spec}: its scoring process sent a malformed {name}")
            return value

        tasks = field("tasks", (list, type(None)))
        self.tasks = None if tasks is None else tuple(str(t) for t in tasks)
        self.observes = tuple(str(k) for k in field("observes", (list,)))
        self.score_kind = str(field("score_kind", (str,)))
        mode = field("control_mode", (str, type(None)))
        if mode is not None:
            self.control_mode = mode
        self.closed_loop = bool(field("closed_loop", (bool,)))
        self.content_hash = field("content_hash", (str, type(None)))
        self.differentiable = bool(field("differentiable", (bool,)))

    def _call(self, op: str, batch: Batch, timeout: float | None, limit: int) -> tuple[dict, dict]:
        with self._lock:
            if self._pid != os.getpid():  # a forked copy of the process that started the child: its own child
                self._start()
            header, arrays = self._child.call({"op": op, "env_id": batch.env_id}, batch_arrays(batch), timeout, limit)
        if "raised" in header:
            raise Raised(str(header["raised"]), str(header.get("message", "")))
        if "audit_error" in header:
            raise AuditError(str(header["audit_error"]))
        return header, arrays

    def scores(self, batch: Batch, timeout: float | None) -> tuple[np.ndarray, str | None]:
        """Scores float64 [B] (NaN where malformed) and what was malformed; TimedOut past `timeout` seconds, ChildGone
        when the child ends, execs or breaks the protocol, Raised when the model raised."""
        header, arrays = self._call("score", batch, timeout, 8 * len(batch))
        return _expect(arrays, "scores", (len(batch),)), _problem(header)

    def scores_and_grads(self, batch: Batch, timeout: float | None) -> tuple[np.ndarray, str | None, np.ndarray]:
        """`scores`, and the action gradients float64 [B, H, A]; gradients of another shape come back as a zero
        view of that shape (for the caller's shape check)."""
        header, arrays = self._call("grad", batch, timeout, 8 * (len(batch) + batch.actions.size))
        scores = _expect(arrays, "scores", (len(batch),))
        shape = header.get("grad_shape")
        if shape is not None:
            if not (isinstance(shape, list) and len(shape) <= 32 and all(type(d) is int and d >= 0 for d in shape)):
                raise ChildGone("a malformed gradient shape")
            return scores, _problem(header), np.broadcast_to(np.float64(0), tuple(shape))
        return scores, _problem(header), _expect(arrays, "grad", batch.actions.shape)

    def score(self, batch: Batch) -> np.ndarray:
        return self.scores(batch, self.timeout)[0]

    def score_and_grad(self, batch: Batch) -> tuple[np.ndarray, np.ndarray]:
        scores, _, grad = self.scores_and_grads(batch, self.timeout)
        return scores, grad


def _expect(arrays: Mapping[str, np.ndarray], name: str, shape: tuple[int, ...]) -> np.ndarray:
    """The reply's float64 array `name` of `shape`; ChildGone otherwise (the protocol broke)."""
    found = arrays.get(name)
    if found is None or found.dtype != np.float64 or found.shape != shape:
        raise ChildGone(f"a reply without {name} float64 {list(shape)}")
    return found


def _problem(header: Mapping[str, Any]) -> str | None:
    problem = header.get("problem")
    return None if problem is None else str(problem)[:2000]
