"""Exceptions the CLI and the pytest plugin turn into one readable line."""

import re


class AuditError(Exception):
    """Base class for user-facing errors (bad input, bad configuration)."""


class AuditSetError(AuditError):
    """An audit set on disk is missing, incomplete, corrupted or inconsistent."""


class SimulatorUnavailable(AuditError):
    """ManiSkill/SAPIEN cannot be imported or cannot create an environment here."""


class ModelError(AuditError):
    """The model's own code raised while scoring: a broken model (a usage error), not a failed audit."""


FIXED_BATCH_HINT = (
    "the model seems to be exported for one fixed batch size; export it with a dynamic batch dimension "
    "(torch.export.export(..., dynamic_shapes=...) with torch.export.Dim('batch') on dimension 0 of every input; "
    "torch.onnx.export(..., dynamic_axes=...) with dimension 0 of every input and output named 'batch')")

# onnxruntime names each wrong dimension of an input: `index: I Got: N Expected: M` (I = 0 is the batch)
ONNX_BATCH_DIM = re.compile(r"\bindex: 0 Got: \d+ Expected: \d+")
ONNX_OTHER_DIM = re.compile(r"\bindex: [1-9]\d* Got: \d+ Expected: \d+")

# (phrases or patterns any of which marks a common cause, what to do about it); matched against an error's text
HINTS: tuple[tuple[tuple[str | re.Pattern[str], ...], str], ...] = (
    (("Guard failed", "size()[0] ==", "Dynamic batch", ONNX_BATCH_DIM), FIXED_BATCH_HINT),  # .pt2, ONNX
    (("mat1 and mat2 shapes cannot be multiplied", "size mismatch", "shapes cannot be", ONNX_OTHER_DIM,
      "must match the size of tensor", "input width"),
     "the model's input width does not match this set's inputs: compare it with `wmaudit show --layout` (obs0 and "
     "goal widths differ per task); a model made for some tasks only should declare `tasks`, or run with "
     "--audit-tasks / --tasks"),
    (("expected scalar type", "expected dtype", "tensor(double)", "must have the same dtype"),
     "the model gets float32 arrays (task_index as int64): cast inside the model, or export it for float32 inputs"),
    (("cuda:", "CUDA", "same device", "device type"),
     "the model gets CPU arrays: move them to its device inside score(), or load its weights with map_location='cpu'"),
)


def _names(phrase: str | re.Pattern[str], message: str) -> bool:
    return bool(phrase.search(message)) if isinstance(phrase, re.Pattern) else phrase in message


def hint(message: str) -> str | None:
    """What to try for an error whose text names a common cause (fixed export batch size, input width, dtype,
    device), or None."""
    found = [advice for phrases, advice in HINTS if any(_names(p, message) for p in phrases)]
    return "; ".join(found) if found else None


def with_hint(message: str) -> str:
    """The message, and on a line of its own the hint for it, if any."""
    advice = hint(message)
    return f"{message}\nhint: {advice}" if advice else message
