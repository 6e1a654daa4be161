"""The scoring child (`usercode.Child` running `serve`): load the model the first message names, here, then answer
each batch with its scores (and action gradients) until the parent closes the pipe."""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.usercode import guarded, serve_forever
from worldmodel_audit.models.isolated import BATCH_ARRAYS
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.models.scoring import as_scores, is_differentiable
from worldmodel_audit.models.spec import load_here


def serve(request_fd: int, reply_fd: int) -> None:
    """Answer the parent's messages on these pipes: the first loads the model, each later one scores a batch."""
    held: list[LoadedModel] = []

    def answer(header: dict[str, Any], arrays: dict[str, np.ndarray]) -> tuple[Mapping[str, Any], dict]:
        if not held:
            return _load(header, held), {}
        return _answer(held[0], header, arrays)

    serve_forever(request_fd, reply_fd, answer)


def _load(header: Mapping[str, Any], held: list[LoadedModel]) -> dict[str, Any]:
    """Load the model; its declarations, or {"error": the one line saying why it cannot load}."""
    spec = str(header.get("spec"))
    try:
        loaded = load_here(spec, header.get("model_class"), header.get("args") or {}, header.get("score_kind"),
                           header.get("tasks"))
        with guarded():  # its declarations may be properties: code of the model's
            doc = {"tasks": None if loaded.tasks is None else [str(t) for t in loaded.tasks],
                   "observes": list(loaded.observes), "control_mode": loaded.control_mode,
                   "score_kind": str(getattr(loaded.model, "score_kind", "probability")),
                   "closed_loop": loaded.closed_loop, "differentiable": is_differentiable(loaded),
                   "content_hash": None if loaded.content_hash is None else str(loaded.content_hash)}
    except AuditError as exc:
        return {"error": str(exc)}
    except (Exception, SystemExit) as exc:
        return {"error": f"model spec {spec!r}: loading it raised {type(exc).__name__}: {exc}"}
    held.append(loaded)
    return doc


def _answer(loaded: LoadedModel, header: Mapping[str, Any], arrays: dict[str, np.ndarray]) -> tuple[dict, dict]:
    """One batch's scores (`op` score) or scores and gradients (`op` grad), or what the model raised."""
    batch = Batch(str(header.get("env_id")), **{k: v for k, v in arrays.items() if k in BATCH_ARRAYS})
    try:
        with guarded():
            if header.get("op") == "score":
                scores, problem = as_scores(loaded.model.score(batch), len(batch))
                return {"problem": problem}, {"scores": scores}
            out, grad = loaded.model.score_and_grad(batch)
            scores, problem = as_scores(out, len(batch))
            grad = np.asarray(grad, np.float64)
    except (Exception, SystemExit) as exc:  # an AuditError of score_and_grad is the caller's to see as one
        if isinstance(exc, AuditError) and header.get("op") == "grad":
            return {"audit_error": str(exc)}, {}
        return {"raised": type(exc).__name__, "message": str(exc)}, {}
    if grad.shape != batch.actions.shape:
        return {"problem": problem, "grad_shape": list(grad.shape)}, {"scores": scores}
    return {"problem": problem}, {"scores": scores, "grad": grad}
