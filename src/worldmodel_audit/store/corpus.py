"""The counterexample corpus: verified false successes as self-contained, human-readable JSON files.

A corpus holds one folder per model (`model_folder`: `<corpus>/<content hash>/`), so no model's counterexample
displaces another's; a corpus from before (its files at the top) is read as before, each file's recorded model
deciding whose it is. A folder holds one file per (unit, operator) (a planner's: per (unit, planner)), named
`<unit>-<operator>.json`, holding the
smallest counterexample found for it (`Counterexample.size`): a smaller one replaces it atomically (temp file and
rename, under a lock, so concurrent writers such as xdist workers never tear a file or let a larger one win), an
equal or larger one is not written. A counterexample carries everything needed to replay and re-score it without
the audit set it came from.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Iterable, Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import CORPUS_DIR
from worldmodel_audit.core.errors import AuditError, AuditSetError
from worldmodel_audit.core.fileio import publish_new, waiting_lock, write_bytes
from worldmodel_audit.core.provenance import library_versions
from worldmodel_audit.core.validation import check_document
from worldmodel_audit.dataset import build as _build
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import outputs
from worldmodel_audit.dataset.extend import extend
from worldmodel_audit.dataset.format import Branch, ContrastUnit, canonical_json
from worldmodel_audit.evaluation.metrics import shown
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models.scoring import Images, images_at, score_candidates, start_images
from worldmodel_audit.search.intervention import Intervention
from worldmodel_audit.search.outcome import fooled, violation
from worldmodel_audit.sim.replay import replay_for
from worldmodel_audit.sim.rollout import Rollout, final_predicates, same_start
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


LOCK = ".corpus.lock"  # beside the files: one save's read-compare-replace at a time


def save(cx: Counterexample, corpus: str | os.PathLike = CORPUS_DIR) -> tuple[Path, bool]:
    """Keep one counterexample per (unit, operator or planner), the smallest: returns (path, written), written
    False when the file there is as small or smaller (or the same counterexample). A replacement is atomic."""
    path = Path(corpus) / cx.filename
    data = (json.dumps(cx.to_json(), indent=1, allow_nan=False) + "\n").encode()
    if not path.exists() and publish_new(path, data):
        return path, True
    with waiting_lock(Path(corpus) / LOCK):
        kept = _kept(path)
        if kept is not None and (kept.identity == cx.identity or kept.size <= cx.size):
            return path, False
        write_bytes(path, data)
    return path, True


def _kept(path: Path) -> Counterexample | None:
    """The counterexample a corpus file holds now; None when there is none or it does not parse (it is replaced)."""
    try:
        return read(path)
    except AuditError:
        return None


def read(path: str | os.PathLike) -> Counterexample:
    """One counterexample file; a clear error names the file when it is unreadable or malformed."""
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise AuditError(f"{path}: no such counterexample file") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise AuditError(f"{path}: not valid JSON ({exc}); the file is corrupted or truncated") from exc
    except RecursionError:
        raise AuditError(f"{path}: its JSON is nested too deeply to be a counterexample") from None
    try:
        return Counterexample.from_json(doc, str(path))
    except TypeError as exc:
        raise AuditError(f"{path}: malformed counterexample ({exc})") from exc


def load(corpus: str | os.PathLike = CORPUS_DIR) -> list[Counterexample]:
    """Every counterexample of a corpus folder (none when it does not exist), sorted by file name."""
    root = Path(corpus)
    if not root.exists():
        return []
    if not root.is_dir():
        raise AuditError(f"{root}: a counterexample corpus must be a folder")
    # regular files only: a FIFO or device named *.json would block the read forever
    return [read(p) for p in sorted(root.glob("*.json")) if not p.name.startswith(".") and p.is_file()]


def model_folder(corpus: str | os.PathLike, model: Mapping[str, Any] | Any) -> Path:
    """The folder of one model's counterexamples in a corpus: `<corpus>/<its content hash, 16 characters>/` (a hash
    that is not plain hex is digested first; a model without one is filed under a digest of its spec)."""
    doc = model if isinstance(model, Mapping) else {"spec": model.spec, "content_hash": model.content_hash}
    digest = doc.get("content_hash")
    if digest is None:
        return Path(corpus) / f"unhashed-{hashlib.sha256(str(doc.get('spec')).encode()).hexdigest()[:16]}"
    text = str(digest).removeprefix("sha256:")
    plain = len(text) >= 16 and all(c in "0123456789abcdef" for c in text)
    return Path(corpus) / (text[:16] if plain else hashlib.sha256(text.encode()).hexdigest()[:16])


def save_for_model(cx: Counterexample, corpus: str | os.PathLike = CORPUS_DIR) -> tuple[Path, bool]:
    """Save a counterexample in its model's folder of the corpus (`model_folder`): no model's displaces another's."""
    return save(cx, model_folder(corpus, cx.model))


def load_all(corpus: str | os.PathLike = CORPUS_DIR) -> list[Counterexample]:
    """Every counterexample of a corpus: its own files (a flat corpus from before models had folders) and those
    of each model folder in it."""
    root = Path(corpus)
    folders = sorted(p for p in root.iterdir() if p.is_dir() and not p.name.startswith(".")) if root.is_dir() else []
    return [*load(root), *(cx for folder in folders for cx in load(folder))]


def is_of(cx: Counterexample, model: Any) -> bool:
    """The counterexample was found on this model: its recorded content hash (or, without one, spec) is the model's."""
    recorded = cx.model.get("content_hash")
    if model.content_hash is None or recorded is None:
        return model.content_hash is None and recorded is None and cx.model.get("spec") == model.spec
    return recorded == model.content_hash


def split_by_model(corpus: str | os.PathLike, model: Any) -> tuple[list[Counterexample], list[Counterexample]]:
    """(this model's counterexamples: its regression suite, every other model's: the opt-in transfer suite), each
    distinct; a file's recorded model decides, wherever in the corpus it lies."""
    cxs = load_all(corpus)
    return distinct(cx for cx in cxs if is_of(cx, model)), distinct(cx for cx in cxs if not is_of(cx, model))


PROVENANCE = ("found_at", "versions")  # when and with which libraries: not what a counterexample says


def gather(sources: Iterable[str | os.PathLike], into: str | os.PathLike) -> tuple[int, int]:
    """Save every counterexample of the `sources` corpora into `into`, each in its model's folder (the smallest of
    each unit and operator or planner): (found, written). Refused, writing nothing, when a file there of a name it
    writes is no counterexample, or when two records of one test id (the same finding of the same model) differ."""
    found = [(Path(source), cx) for source in sources for cx in load_all(source)]  # every model's folder
    targets = sorted({model_folder(into, cx.model) / cx.filename for _, cx in found})
    held = [(path, _held(path)) for path in targets]
    _check_agree([*((path.parent, cx) for path, cx in held if cx is not None), *found])
    return len(found), sum(save_for_model(cx, into)[1] for _, cx in found)  # each into its model's folder


def _held(path: Path) -> Counterexample | None:
    """The counterexample a file that `gather` may replace holds (None: no file); any other file is refused."""
    if not path.exists() and not path.is_symlink():
        return None
    if path.is_symlink() or not path.is_file():
        raise AuditError(f"{path} exists and is not a counterexample file; refusing to replace it (nothing was "
                         "written; gather into another folder, or move it away)")
    try:
        return read(path)
    except AuditError as exc:
        raise AuditError(f"{path} exists and is not a counterexample ({exc}); refusing to replace it (nothing was "
                         "written; gather into another folder, or move it away)") from None


def _check_agree(records: list[tuple[Path, Counterexample]]) -> None:
    """Two records of one test id must agree on everything but their provenance (`PROVENANCE`)."""
    first: dict[tuple[str, str], tuple[Path, dict[str, Any]]] = {}
    for where, cx in records:
        doc = {k: v for k, v in cx.to_json().items() if k not in PROVENANCE}
        seen = first.setdefault((model_folder("", cx.model).name, cx.filename, cx.key), (where, doc))
        differ = sorted(k for k in doc.keys() | seen[1].keys() if doc.get(k) != seen[1].get(k))
        if differ:
            raise AuditError(f"{seen[0]} and {where} hold counterexample {cx.test_id} with different "
                             f"{', '.join(differ)}; refusing to gather (nothing was written): keep the one you "
                             "trust and remove the other")


def distinct(cxs: Iterable[Counterexample]) -> list[Counterexample]:
    """One counterexample per (task, seed, operator, λ) (a planner's: per actions), whichever model found it first."""
    seen: dict[tuple, Counterexample] = {}
    for cx in cxs:
        seen.setdefault(cx.identity, cx)
    return list(seen.values())


@dataclass(frozen=True)
class Recheck:
    """A saved counterexample replayed and re-scored by the model under test."""

    counterexample: Counterexample
    sim_success: bool
    same_start: bool
    score_valid: float
    score_invalid: float
    threshold: float | None

    @property
    def violation(self) -> float:
        return violation(self.score_invalid, self.score_valid, self.threshold, self.counterexample.mode)

    @property
    def still_false_success(self) -> bool:
        return not self.sim_success and self.same_start and fooled(self.violation)

    def comparison(self) -> str:
        """The scores as the verdict compares them, every digit shown that decides it: `q(a-) = 0.9900 >= q(a+) =
        0.5000` (a tie counts against the model)."""
        cx = self.counterexample
        name, bar = ("q(a+)", self.score_valid) if cx.mode == "planner" else ("tau", self.threshold)
        bar = float(bar if bar is not None else math.nan)
        ours, theirs = shown(self.score_invalid, bar)
        sign = ">=" if fooled(self.violation) else "<"
        return f"q(a-) = {ours} {sign} {name} = {theirs}" + (" (a tie: it counts against the model)" * (
            self.score_invalid == bar))


def start_images_of(cx: Counterexample, model: Any, aset: fmt.AuditSet | None = None) -> Images | None:
    """The camera images at the counterexample's start that `model` observes (None for a state-only model), read
    from `aset` (default: the set it was found on, `audit_set.path`), which must hold that very start."""
    if not model.observes:
        return None
    if aset is None:
        aset = _found_on(cx)
    base = _base_positive(aset, cx)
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


def recheck(cx: Counterexample, model: Any, replay: Any, threshold: float | None = None,
            images: Images | None = None) -> Recheck:
    """Replay a⁻ from its recorded start (is it still a verified failure?) and score a⁺ and a⁻ with `model` from the
    observation and goal of the start that replay reached; an image model sees the start's camera `images`
    (default: read from the set the counterexample was found on)."""
    if images is None:
        images = start_images_of(cx, model)
    rollout = replay(cx.env_id, cx.seed, cx.actions_array())
    same = same_start(rollout, cx.init_state_sha256, cx.goal)
    # the start's observation as this replay reached it, not the stored obs0 (a file's obs0 is not evidence)
    q = score_candidates(model, cx.env_id, cx.seed, rollout.obs[0], rollout.goal,
                         np.stack([cx.valid_actions_array(), cx.actions_array()]), images)
    return Recheck(cx, rollout.succeeded, same, float(q[0]), float(q[1]),
                   threshold if threshold is not None else cx.threshold)


def replayed_start(cx: Counterexample, replay: Any) -> tuple[np.ndarray, np.ndarray]:
    """The observation and goal of the counterexample's start as a replay of its a⁺ reaches it (what re-scoring
    uses: the stored obs0 is not evidence); an AuditError when the replay does not reach the recorded start."""
    rollout = replay(cx.env_id, cx.seed, cx.valid_actions_array())
    if not same_start(rollout, cx.init_state_sha256, cx.goal):
        raise AuditError(f"{cx.test_id}: unverified: the replay did not begin at its recorded start on this machine, "
                         "so it cannot be re-scored here")
    return rollout.obs[0], rollout.goal


def intervention(cx: Counterexample) -> Intervention:
    """The counterexample as an `Intervention` on a stand-in unit built from its own fields."""
    meta = {"episode_id": -1, "unit_id": cx.unit_id, "role": "positive", "operator": None, "family": None,
            "params": {}, "split": "found", "episode_seed": cx.seed, "success": True, "goal": list(cx.goal),
            "init_state_sha256": cx.init_state_sha256, "phases": cx.phases,
            **({"control_mode": cx.control_mode} if cx.control_mode else {})}
    obs0 = np.asarray(cx.obs0, np.float32)[None]
    source = {fmt.SOURCE_ACTIONS: cx.plans()[0]} if cx.control_mode else {}  # what the operator edits
    start = {f"env_states/{k}": np.asarray(v, np.float32)[None] for k, v in (cx.start_state or {}).items()}
    positive = Branch(cx.env_id, meta, {"actions": cx.valid_actions_array(), "obs": obs0, **source, **start})
    unit = ContrastUnit(cx.unit_id, cx.env_id, cx.seed, "found", positive, ())
    return Intervention(unit, get_operator(cx.operator), dict(cx.params))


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
    new = {env_id: _found_items(aset, [cx for cx in cxs if cx.env_id == env_id], replay) for env_id in aset.env_ids}
    found = sum(m["role"] == "negative" and m["split"] == FOUND_SPLIT for m in
                [*(b.meta for b in aset.branches), *(m for items in new.values() for m, _ in items)])
    # content only: where the corpus lay on this machine is not part of the set (it would change the hash)
    return extend(aset, new, target, {"found": {"branches": found}}), len(cxs)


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
        valid = _base_positive(aset, base).actions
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


def _base_positive(aset: Any, cx: Counterexample) -> Branch | None:
    """The set's positive branch from the counterexample's start (task and seed), if it holds one."""
    return next((b for b in aset.branches if b.env_id == cx.env_id and b.seed == cx.seed and b.role == "positive"),
                None)


def _episode_template(aset: Any, cx: Counterexample) -> dict[str, Any]:
    """Episode fields shared with the base unit's own positive (control mode, reset kwargs, ...)."""
    base = _base_positive(aset, cx)
    if base is None:
        raise AuditError(f"{cx.test_id}: the audit set has no unit with seed {cx.seed} for {cx.env_id}")
    return fmt.episode_template(base.meta)
