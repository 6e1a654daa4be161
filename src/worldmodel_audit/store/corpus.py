"""The counterexample corpus: verified false successes as self-contained, human-readable JSON files.

The one module callers use (`from worldmodel_audit.store import corpus`, `wma.corpus`); each job lives in its own:
the record (`counterexample`), the files (`folders`: one folder per model, the smallest counterexample per unit and
operator), the starts a re-check reads (`starts`), and merging into an audit set (`merge`). Re-checking a saved one
against a model is the λ search's (`search.saved`).
"""

from __future__ import annotations

from worldmodel_audit.models.scoring import Images
from worldmodel_audit.store.counterexample import (
    FORMAT,
    PLANNER_FAMILY,
    Counterexample,
    actions_digest,
    from_attempt,
    from_evaluation,
    shrunk,
)
from worldmodel_audit.store.folders import (
    LOCK,
    PROVENANCE,
    distinct,
    gather,
    is_of,
    load,
    load_all,
    model_folder,
    read,
    save,
    save_for_model,
    split_by_model,
)
from worldmodel_audit.store.merge import FOUND_SPLIT, merge
from worldmodel_audit.store.starts import replayed_start, start_images_of

__all__ = ["FORMAT", "FOUND_SPLIT", "LOCK", "PLANNER_FAMILY", "PROVENANCE", "Counterexample", "Images",
           "actions_digest", "distinct", "from_attempt", "from_evaluation", "gather", "is_of", "load", "load_all",
           "merge", "model_folder", "read", "replayed_start", "save", "save_for_model", "shrunk", "split_by_model",
           "start_images_of"]
