"""Where a saved counterexample starts: the audit set's branch from that start, its camera images, its replayed
observation (what re-scoring reads: a file's stored obs0 is not evidence).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError, AuditSetError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset.format import Branch
from worldmodel_audit.models.scoring import Images, images_at
from worldmodel_audit.sim.rollout import same_start
from worldmodel_audit.store.counterexample import Counterexample


def start_images_of(cx: Counterexample, model: Any, aset: fmt.AuditSet | None = None) -> Images | None:
    """The camera images at the counterexample's start that `model` observes (None for a state-only model), read
    from `aset` (default: the set it was found on, `audit_set.path`), which must hold that very start."""
    if not model.observes:
        return None
    if aset is None:
        aset = _found_on(cx)
    base = base_positive(aset, cx)
    if base is None or base.init_state_sha256 != cx.init_state_sha256:
        raise AuditError(f"{cx.test_id}: {aset.label} holds no start of {cx.env_id} seed {cx.seed} with the "
                         "counterexample's state hash, so it has no camera images of it; pass the set it was found on")
    return images_at(model, aset, cx.env_id, cx.seed)


def _found_on(cx: Counterexample) -> fmt.AuditSet:
    """The audit set a counterexample was found on, by the path it records (its images lie outside the record)."""
    path = cx.audit_set.get("path") or ""
    try:
        return fmt.load(path, verify=False)  # only its start images are read, and each is checked against its hash
    except AuditSetError as exc:
        raise AuditError(f"{cx.test_id}: the model observes camera images, which come from the audit set the "
                         f"counterexample was found on ({path!r}), and that set does not load here ({exc}); pass "
                         "the set (--set)") from exc


def replayed_start(cx: Counterexample, replay: Any) -> tuple[np.ndarray, np.ndarray]:
    """The observation and goal of the counterexample's start as a replay of its a⁺ reaches it (what re-scoring
    uses: the stored obs0 is not evidence); an AuditError when the replay does not reach the recorded start."""
    rollout = replay(cx.env_id, cx.seed, cx.valid_actions_array())
    if not same_start(rollout, cx.init_state_sha256, cx.goal):
        raise AuditError(f"{cx.test_id}: unverified: the replay did not begin at its recorded start on this machine, "
                         "so it cannot be re-scored here")
    return rollout.obs[0], rollout.goal


def base_positive(aset: Any, cx: Counterexample) -> Branch | None:
    """The set's positive branch from the counterexample's start (task and seed), if it holds one."""
    return next((b for b in aset.branches if b.env_id == cx.env_id and b.seed == cx.seed and b.role == "positive"),
                None)
