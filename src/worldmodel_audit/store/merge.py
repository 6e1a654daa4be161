"""Merging a corpus into an audit set: its counterexamples become contrast units of split `found`, every branch
replayed here first.
"""

from __future__ import annotations

import os
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import outputs
from worldmodel_audit.dataset.extend import extend
from worldmodel_audit.dataset.format import Branch
from worldmodel_audit.dataset.summary import summarize
from worldmodel_audit.sim.replay import replay_for
from worldmodel_audit.sim.rollout import Rollout, same_start
from worldmodel_audit.store.counterexample import PLANNER_FAMILY, Counterexample, actions_digest
from worldmodel_audit.store.folders import distinct, load_all
from worldmodel_audit.store.starts import base_positive

FOUND_SPLIT = "found"


def merge(corpus_dir: str | os.PathLike, set_path: str | os.PathLike,
          out: str | os.PathLike | None = None, replay: Any = None) -> tuple[Path, int]:
    """Add the corpus's counterexamples to an audit set as contrast units of split `found`.

    Each found unit holds the base's valid branch and its found negatives, all replayed here: a counterexample
    whose replay no longer fails from the valid branch's start is refused. `found` units never set thresholds.
    The output (`out`, else the set itself) is locked from before the set is read until the new one is in place.
    """
    source = fmt.resolve_set_path(set_path)
    if out is None and fmt.set_label(source) == fmt.REFERENCE_NAME:
        raise AuditError("refusing to merge into the shipped reference set in place: it is package data; "
                         "write the extended set elsewhere with --out DIR")
    target = Path(out) if out is not None else source
    with outputs.writing(target):
        return _merge(corpus_dir, source, target, out is not None, replay)


def _merge(corpus_dir: str | os.PathLike, source: Path, target: Path, elsewhere: bool,
           replay: Any) -> tuple[Path, int]:
    aset = fmt.load(source)
    if elsewhere:
        outputs.require_replaceable(target)
    if not Path(corpus_dir).is_dir():
        raise AuditError(f"{corpus_dir}: no such corpus folder")
    replay = replay or replay_for(aset)
    cxs = distinct(load_all(corpus_dir))
    for cx in cxs:
        cx.check_consistent(f"{corpus_dir}/{cx.filename}")
    foreign = sorted({cx.env_id for cx in cxs} - set(aset.env_ids))
    if foreign:
        raise AuditError(f"{corpus_dir} holds counterexamples of {', '.join(foreign)}, which {aset.label} does not "
                         "cover; merge them into a set of that task")
    other = sorted({cx.sim_backend for cx in cxs} - {aset.sim_backend})
    if other:
        raise AuditError(f"{corpus_dir} holds counterexamples verified on {', '.join(other)} physics, but "
                         f"{aset.path} was labelled on {aset.sim_backend} physics; merge each into a set of its own")
    modes = sorted({str(cx.control_mode) for cx in cxs if cx.control_mode != aset.control_mode})
    if modes:
        raise AuditError(f"{corpus_dir} holds counterexamples with actions in another control mode ({', '.join(modes)}"
                         f") than {aset.label} ({aset.control_mode or 'the tasks own'}); merge each into its own set")
    known = {_branch_identity(b) for b in aset.branches if b.split == FOUND_SPLIT}
    cxs = [cx for cx in cxs if cx.identity not in known]
    if not cxs and not elsewhere and _unchanged(aset):
        return target, 0  # every counterexample is in the set already: a rewrite would write the same content
    new = {env_id: _found_items(aset, [cx for cx in cxs if cx.env_id == env_id], replay) for env_id in aset.env_ids}
    found = sum(m["role"] == "negative" and m["split"] == FOUND_SPLIT for m in
                [*(b.meta for b in aset.branches), *(m for items in new.values() for m, _ in items)])
    # content only: where the corpus lay on this machine is not part of the set (it would change the hash)
    return extend(aset, new, target, {"found": {"branches": found}}), len(cxs)


def _unchanged(aset: Any) -> bool:
    """The set's manifest already says what `extend` would recompute for it with nothing added (its summary and
    the count of found branches)."""
    metas = [b.meta for b in aset.branches]
    found = sum(m["role"] == "negative" and m["split"] == FOUND_SPLIT for m in metas)
    record = {**summarize(metas, aset.manifest.get("excluded", [])), "found": {"branches": found}}
    return all(aset.manifest.get(key) == value for key, value in record.items())


def _branch_identity(b: Branch) -> tuple:
    """A found branch's identity, as `Counterexample.identity` reads it."""
    what = actions_digest(b.actions) if b.family == PLANNER_FAMILY else tuple(sorted(b.params.items()))
    return b.env_id, b.seed, b.operator, what


def _found_items(aset: Any, cxs: list[Counterexample], replay: Any) -> list[tuple[dict, dict]]:
    """Each unit's found branches: its valid branch (unless an earlier merge added its found unit) and every
    counterexample's a⁻, each replayed; every counterexample's own a⁺ must be the unit's valid branch in the set."""
    items: list[tuple[dict, dict]] = []
    by_unit: dict[str, list[Counterexample]] = {}
    for cx in cxs:
        by_unit.setdefault(cx.unit_id, []).append(cx)
    merged = {b.unit_id for b in aset.branches if b.split == FOUND_SPLIT and b.role == "positive"}
    for unit_id, group in sorted(by_unit.items()):
        base = group[0]
        template = _episode_template(aset, base)
        valid = base_positive(aset, base).actions
        for cx in group:
            if not np.array_equal(cx.valid_actions_array(), valid):
                raise AuditError(f"{cx.test_id}: its a⁺ is not the valid branch of {unit_id} in {aset.label} (edited, "
                                 "or found on another set); merge it into the set it was found on")
        positive = _with_source(replay(base.env_id, base.seed, base.valid_actions_array()), base, valid=True)
        if not positive.succeeded or not same_start(positive, base.init_state_sha256, base.goal):
            raise AuditError(f"{unit_id}: the valid branch no longer succeeds from the recorded start on replay")
        found_id = f"{unit_id}-{FOUND_SPLIT}"
        rows = [] if found_id in merged else [(template | {"role": "positive", "operator": None, "family": None,
                                                           "params": {}, "success": True, "phases": base.phases},
                                               positive)]  # a unit has one valid branch, however often merged
        for cx in group:
            rollout = _with_source(replay(cx.env_id, cx.seed, cx.actions_array()), cx, valid=False)
            if rollout.succeeded or not same_start(rollout, positive.init_state_sha256, positive.goal):
                raise AuditError(f"{cx.test_id}: no longer a verified failure from the valid branch's start")
            rows.append((template | {"role": "negative", "operator": cx.operator, "family": cx.family,
                                     "params": dict(cx.params), "success": False, "phases": None}, rollout))
        for meta, rollout in rows:
            meta |= {"unit_id": found_id, "split": FOUND_SPLIT,
                     "init_state_sha256": rollout.init_state_sha256, "goal": [float(x) for x in rollout.goal]}
            items.append((meta, fmt.rollout_arrays(rollout)))
    return items


def _with_source(rollout: Rollout, cx: Counterexample, valid: bool) -> Rollout:
    """A converted counterexample's replay with the end-effector plan it came from, stored as a converted set
    stores it (a planner's pick has none: it was planned in the set's own mode)."""
    key = "source_valid_actions" if valid else "source_actions"
    if cx.control_mode is None or key not in cx.extra:
        return rollout
    return replace(rollout, source_actions=np.asarray(cx.extra[key], np.float32))


def _episode_template(aset: Any, cx: Counterexample) -> dict[str, Any]:
    """Episode fields shared with the base unit's own positive (control mode, reset kwargs, ...)."""
    base = base_positive(aset, cx)
    if base is None:
        raise AuditError(f"{cx.test_id}: the audit set has no unit with seed {cx.seed} for {cx.env_id}")
    return fmt.episode_template(base.meta)
