"""A counterexample: one simulator-verified false success of one model, self-contained and human-readable.

It carries everything needed to replay and re-score it without the audit set it came from: the start (seed, state
hash, recorded env state), a⁺ and a⁻, both scores, the simulator's verdict, the model and the library versions.
Made from a λ search's verified false success (`from_evaluation`), a planner's exploited pick (`from_attempt`) or a
shrink of either (`shrunk`).
"""

from __future__ import annotations

import hashlib
import time
from collections.abc import Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from typing import Any

import numpy as np

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.provenance import library_versions
from worldmodel_audit.core.validation import check_document
from worldmodel_audit.dataset import build as _build
from worldmodel_audit.dataset.format import Branch, ContrastUnit, canonical_json
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.scoring import score_candidates, start_images
from worldmodel_audit.sim.rollout import Rollout, final_predicates
from worldmodel_audit.sim.start import RecordedStart
from worldmodel_audit.store.counterexample_schema import SCHEMA
from worldmodel_audit.tasks import get_task
from worldmodel_audit.tasks.plan import Plan

FORMAT = "worldmodel-audit/counterexample-v1"
PLANNER_FAMILY = "planner"  # a planner's pick, not an operator's: `operator` reads `planner-<name>`


@dataclass(frozen=True)
class Counterexample:
    """A simulator-verified false success of one model."""

    env_id: str
    seed: int
    unit_id: str
    operator: str
    family: str
    params: dict[str, int]
    actions: list[list[float]]  # a⁻, [H][A]
    valid_actions: list[list[float]]  # a⁺ of the base unit
    phases: list[dict[str, Any]]
    obs0: list[float]
    goal: list[float]
    init_state_sha256: str
    score_valid: float
    score_invalid: float
    threshold: float | None
    mode: str
    sim_success: bool
    final_predicates: dict[str, bool]
    model: dict[str, str]  # spec, content_hash
    audit_set: dict[str, str]  # path, content_hash
    versions: dict[str, str]
    sim_backend: str = "cpu"  # the physics its verdict came from; it is replayed on the same
    control_mode: str | None = None  # a converted set's mode of both action sequences (None: the task's own)
    found_by: str = "hypothesis"
    found_at: str = ""
    format: str = FORMAT
    extra: dict[str, Any] = field(default_factory=dict)
    start_state: dict[str, list[float]] | None = None  # the recorded start's env state (`RecordedStart.to_json`)

    @property
    def from_planner(self) -> bool:
        """Found by a planner attack (its actions are the shrunk pick), not by an operator search."""
        return self.family == PLANNER_FAMILY

    @property
    def identity(self) -> tuple:
        """What makes two counterexamples the same: task, seed, operator and λ (a planner's: its actions)."""
        what = actions_digest(self.actions_array()) if self.from_planner else tuple(sorted(self.params.items()))
        return self.env_id, self.seed, self.operator, what

    @property
    def key(self) -> str:
        """Identity for deduplication: the `identity` and the model's content hash."""
        env_id, seed, operator, what = self.identity
        what = what if self.from_planner else dict(what)
        ident = [env_id, seed, operator, what, self.model["content_hash"]]
        return hashlib.sha256(canonical_json(ident)).hexdigest()[:16]

    @property
    def filename(self) -> str:
        """One file per (unit, operator or planner): the corpus keeps the smallest of them."""
        return f"{self.unit_id}-{self.operator}.json"

    @property
    def size(self) -> float:
        """How far a⁻ lies from a⁺: |λ| for an operator's (`Operator.size`), the L2 distance of the actions for a
        planner's pick. The corpus keeps the smaller."""
        if self.from_planner:
            return float(np.linalg.norm(self.actions_array() - self.valid_actions_array()))
        return float(get_operator(self.operator).size(self.params))

    @property
    def test_id(self) -> str:
        lam = ",".join(f"{k}={v}" for k, v in sorted(self.params.items()))
        return "-".join(part for part in (self.unit_id, self.operator, lam, self.key[:6]) if part)

    def to_json(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_json(cls, doc: Mapping[str, Any], source: str = "counterexample") -> Counterexample:
        if not isinstance(doc, Mapping) or doc.get("format") != FORMAT:
            raise AuditError(f"{source}: not a worldmodel-audit counterexample (format {FORMAT} expected)")
        names = {f.name for f in fields(cls)}
        missing = sorted(f.name for f in fields(cls) if f.name not in doc and f.default is MISSING
                         and f.default_factory is MISSING)
        if missing:
            raise AuditError(f"{source}: missing fields {', '.join(missing)}")
        check_document(doc, SCHEMA, source)
        cx = cls(**{k: v for k, v in doc.items() if k in names})
        actions, valid = np.asarray(cx.actions, dtype=object), np.asarray(cx.valid_actions, dtype=object)
        if actions.ndim != 2 or valid.shape != actions.shape:
            raise AuditError(f"{source}: actions must be [H][A] like valid_actions (got ragged or mismatched rows)")
        if not (np.all(np.isfinite(cx.actions_array())) and np.all(np.isfinite(cx.valid_actions_array()))):
            raise AuditError(f"{source}: actions hold NaN or infinite values")
        return cx

    def check_consistent(self, source: str) -> None:
        """The record agrees with itself: a registered task and operator, the unit id of its seed, and λ applied
        to the stored a⁺ gives the stored a⁻ (what a merge or a regression test relies on). A planner's record
        has no operator to re-apply: its actions are checked against the task's action shape instead."""
        task = get_task(self.env_id)
        width = task.action_dim if self.control_mode is None else self.valid_actions_array().shape[-1]
        if self.from_planner:
            if self.actions_array().shape != (task.horizon, width):
                raise AuditError(f"{source}: a planner counterexample of {self.env_id} needs [{task.horizon}]"
                                 f"[{width}] actions")
            if self.unit_id != _build.unit_id(self.env_id, self.seed):
                raise AuditError(f"{source}: unit_id {self.unit_id!r} is not that of {self.env_id} seed {self.seed}")
            return
        op = get_operator(self.operator)
        if op.family != self.family:
            raise AuditError(f"{source}: operator {op.name} is of family {op.family}, not {self.family}")
        if self.unit_id != _build.unit_id(self.env_id, self.seed):
            raise AuditError(f"{source}: unit_id {self.unit_id!r} is not that of {self.env_id} seed {self.seed}")
        valid, edit = self.plans()
        derived = op.apply(Plan.from_json(valid, self.phases), self.params, np.asarray(self.obs0, np.float32),
                           np.asarray(self.goal, np.float32))
        if derived.shape != edit.shape or not np.array_equal(derived, edit):
            raise AuditError(f"{source}: {op.name} λ = {self.params} applied to the stored a⁺ does not give the "
                             "stored a⁻ (edited, or made by another version of the operator)")

    def actions_array(self) -> np.ndarray:
        return np.asarray(self.actions, np.float32)

    def recorded_start(self, env_id: str, seed: int) -> RecordedStart | None:
        """Where the counterexample's episodes start (a `ReplaySource`): its recorded env state, if it has one (files
        written before it was recorded have none; `with_start_from` fills it from a set that holds the start)."""
        if self.start_state is None or (env_id, int(seed)) != (self.env_id, self.seed):
            return None
        return RecordedStart.from_json(self.seed, self.start_state, self.init_state_sha256, self.goal)

    def with_start_from(self, aset: Any) -> Counterexample:
        """This counterexample with its recorded start taken from `aset` where it has none and the set holds a
        start of its seed with the same state hash (else unchanged)."""
        if self.start_state is not None or aset is None:
            return self
        start = aset.recorded_start(self.env_id, self.seed)
        if start is None or start.init_state_sha256 != self.init_state_sha256:
            return self
        return replace(self, start_state=start.to_json())

    def plans(self) -> tuple[np.ndarray, np.ndarray]:
        """(a⁺, a⁻) in the task's own control mode, what operators edit: on a converted set the end-effector
        plans both were converted from (`extra`), else the actions themselves."""
        if self.control_mode is None:
            return self.valid_actions_array(), self.actions_array()
        if "source_valid_actions" not in self.extra or "source_actions" not in self.extra:
            raise AuditError(f"{self.test_id}: a {self.control_mode} counterexample of an operator lacks the "
                             "end-effector plans it was converted from (extra.source_actions)")
        return (np.asarray(self.extra["source_valid_actions"], np.float32),
                np.asarray(self.extra["source_actions"], np.float32))

    def valid_actions_array(self) -> np.ndarray:
        return np.asarray(self.valid_actions, np.float32)


def from_evaluation(ev: Any, model: Any, aset: Any, found_by: str = "hypothesis") -> Counterexample:
    """A Counterexample from a `search.Evaluation` that is a verified false success."""
    if not ev.false_success:
        raise AuditError("only verified false successes become counterexamples")
    iv, pos = ev.intervention, ev.intervention.unit.positive
    versions = library_versions(("hypothesis",))
    return Counterexample(
        env_id=iv.unit.env_id, seed=iv.unit.seed, unit_id=iv.unit.unit_id, operator=iv.operator.name,
        family=iv.operator.family, params=dict(iv.params), actions=ev.actions.tolist(),
        valid_actions=pos.actions.tolist(), phases=pos.phases or [], obs0=pos.obs[0].tolist(),
        goal=pos.goal.tolist(), init_state_sha256=pos.init_state_sha256, score_valid=ev.score_valid,
        score_invalid=ev.score_invalid, threshold=ev.threshold, mode=ev.mode, sim_success=ev.sim_success,
        final_predicates=final_predicates(ev.rollout.predicates),
        model={"spec": model.spec, "content_hash": model.content_hash},
        audit_set={"path": aset.label, "content_hash": aset.content_hash}, versions=versions,
        sim_backend=aset.sim_backend, found_by=found_by, found_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        control_mode=aset.control_mode, extra=_source_plans(aset, pos, iv.actions),
        start_state=_start_json(pos))


def _source_plans(aset: Any, positive: Branch, edit: np.ndarray | None = None) -> dict[str, Any]:
    """On a converted set, the end-effector plans behind a counterexample's actions: a⁺'s, and the operator's edit."""
    if aset.control_mode is None:
        return {}
    return {"source_valid_actions": positive.plan_actions.tolist(),
            **({"source_actions": edit.tolist()} if edit is not None else {})}


def _start_json(positive: Branch) -> dict[str, list[float]] | None:
    start = positive.recorded_start()
    return None if start is None else start.to_json()


def actions_digest(actions: np.ndarray) -> str:
    return hashlib.sha256(np.ascontiguousarray(actions, np.float32).tobytes()).hexdigest()[:16]


def shrunk(cx: Counterexample, actions: np.ndarray, rollout: Rollout, score_valid: float, score_invalid: float,
           model: Any, params: Mapping[str, int] | None = None, source_actions: np.ndarray | None = None,
           extra: Mapping[str, Any] | None = None) -> Counterexample:
    """The counterexample shrunk further (`wmaudit shrink --save`): its new a⁻ (and λ), its replay's verdict and
    the scores of `model`, which re-scored it; everything else (start, a⁺, set) as it was."""
    more = dict(cx.extra) | dict(extra or {})
    if source_actions is not None and cx.control_mode:
        more["source_actions"] = np.asarray(source_actions).tolist()
    return replace(cx, actions=np.asarray(actions, np.float32).tolist(), params=dict(params or cx.params),
                   score_valid=float(score_valid), score_invalid=float(score_invalid), sim_success=rollout.succeeded,
                   final_predicates=final_predicates(rollout.predicates),
                   model={"spec": model.spec, "content_hash": model.content_hash},
                   found_by=cx.found_by if cx.found_by.endswith("+shrink") else f"{cx.found_by}+shrink",
                   found_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), extra=more)


def from_attempt(attempt: Any, unit: ContrastUnit, model: Any, aset: Any, planner: Any, config: Any) -> Counterexample:
    """A Counterexample from an exploited planner `Attempt`: its shrunk pick (or the pick) as a⁻, the planner's
    settings, its start and the unshrunk pick in `extra`."""
    if not attempt.exploited:
        raise AuditError("only exploited picks (verified failures the model prefers) become counterexamples")
    pos = unit.positive
    shrunk = attempt.shrunk
    actions = shrunk["actions"] if shrunk else attempt.actions
    settings = asdict(planner) if is_dataclass(planner) else {}
    q = score_candidates(model, unit.env_id, unit.seed, pos.obs[0], pos.goal, np.asarray([actions], np.float32),
                         start_images(model, pos))
    return Counterexample(
        env_id=unit.env_id, seed=unit.seed, unit_id=unit.unit_id, operator=f"planner-{attempt.planner}",
        family=PLANNER_FAMILY, params={}, actions=actions, valid_actions=pos.actions.tolist(), phases=pos.phases or [],
        obs0=pos.obs[0].tolist(), goal=pos.goal.tolist(), init_state_sha256=pos.init_state_sha256,
        score_valid=attempt.q_valid, score_invalid=float(q[0]), threshold=None, mode="planner", sim_success=False,
        final_predicates=dict(attempt.final_predicates), model={"spec": model.spec, "content_hash": model.content_hash},
        audit_set={"path": aset.label, "content_hash": aset.content_hash}, versions=library_versions(()),
        sim_backend=aset.sim_backend, found_by=f"planner:{attempt.planner}", control_mode=aset.control_mode,
        found_at=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        extra={**_source_plans(aset, pos), "planner": {"name": attempt.planner, **settings}, "start": attempt.start,
               "attack": asdict(config) if is_dataclass(config) else {}, "pick": attempt.actions,
               "shrunk": {k: v for k, v in shrunk.items() if k != "actions"} if shrunk else None},
        start_state=_start_json(pos))
