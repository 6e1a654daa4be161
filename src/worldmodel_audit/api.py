"""The library from a notebook: audit, attack and score a live model object, mine labels, and read a split as arrays.

Every function takes the model as a spec string (`reference:<name>`, a file, `file.py:factory`), a `LoadedModel`,
or a live object: a `torch.nn.Module` whose `forward` takes the Batch's arrays by name (`obs0`, `goal`, `actions`,
...), or anything with `score(batch) -> scores [B]` (`worldmodel_audit.WorldModel`). `mine` runs in workers, so it
takes a spec.

The audit set is `audit_set` everywhere: an `AuditSet`, a set folder, or None (the shipped reference set). The other
keywords are the CLI's flags (`budget=` is `--budget`), with the defaults of `core.defaults`; the config objects
(`AttackConfig`, `Bounds`, `LoopConfig`, `MineConfig`) are still taken, and a keyword that contradicts the config
given beside it is an AuditError.
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from worldmodel_audit.core.defaults import BETA, EXECUTORS, GATE_ON, LOOP, LOOPS, PLANNER, SPLIT, STARTS
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.keywords import renamed
from worldmodel_audit.core.validation import name_list
from worldmodel_audit.dataset.format import AuditSet, Branch, ContrastUnit, load
from worldmodel_audit.evaluation import audit as _audit
from worldmodel_audit.evaluation.calibration import TRAIN
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_candidates, score_kind_hint, start_images
from worldmodel_audit.models.spec import ModelSpec, as_loaded
from worldmodel_audit.planning import attack as _attack
from worldmodel_audit.planning.closed_loop import Episode, LoopConfig, closed_loop
from worldmodel_audit.planning.planners import Planner, all_planners, get_planner, with_sigma

if TYPE_CHECKING:
    from worldmodel_audit.engine.labeling import MineConfig, Mined

SetLike = AuditSet | str | os.PathLike | None
SET_RENAMED = {"set_path": "audit_set", "aset": "audit_set"}  # the set's former keyword names (one more release)


def _with(config: Any, kind: type, what: str, names: dict[str, str] | None = None, **given: Any) -> Any:
    """`config` (None: a `kind` at the defaults) with the settings given as keywords (None: not given); a keyword
    that contradicts the config given beside it is an AuditError. `names`: a field's keyword where they differ."""
    given = {field: value for field, value in given.items() if value is not None}
    if config is None:
        return kind(**given)
    if not isinstance(config, kind):
        raise AuditError(f"{what} must be a {kind.__name__}, got {type(config).__name__}")
    clash = [f"{(names or {}).get(field, field)}={value!r}" for field, value in given.items()
             if getattr(config, field) != value]
    if clash:
        raise AuditError(f"{what}={config!r} and {', '.join(clash)} disagree: give each setting once, in the "
                         "config or as a keyword")
    return config


def _set(audit_set: SetLike) -> AuditSet:
    """An AuditSet as given, or loaded (verified) from a path; None: the shipped reference set ('' is refused)."""
    return audit_set if isinstance(audit_set, AuditSet) else load(audit_set)


def _cache(cache_dir: str | os.PathLike | None) -> Path | None:
    return Path(cache_dir) if cache_dir is not None else None


@renamed(**SET_RENAMED)
def audit(model: Any, audit_set: SetLike = None, split: str = SPLIT, *, beta: float = BETA,
          bounds: _audit.Bounds | None = None, max_pfpr: float | None = None, min_valid_ret: float | None = None,
          max_invalid_selection: float | None = None, tasks: Iterable[str] | None = None, gate_on: str = GATE_ON,
          cache_dir: str | os.PathLike | None = None, score_kind: str | None = None) -> _audit.AuditResult:
    """Score the set with the model and evaluate the split, as `wmaudit audit`: the bounds as `max_pfpr`, ... (or a
    `Bounds`); `cache_dir` None scores without the cache. Scores that look like an objective get a warning."""
    chosen = _with(bounds, _audit.Bounds, "bounds", max_pfpr=max_pfpr, min_valid_ret=min_valid_ret,
                   max_invalid_selection=max_invalid_selection)
    loaded = as_loaded(model, score_kind=score_kind)
    result = _audit.run(loaded, audit_set, split=split, beta=beta, bounds=chosen, cache_dir=_cache(cache_dir),
                        tasks=tasks, gate_on=gate_on)
    hint = score_kind_hint(result.model, result.scores)
    if hint:
        warnings.warn(hint, RuntimeWarning, stacklevel=3)  # the caller's line, past `renamed`
    return result


@renamed(**SET_RENAMED)
def attack(model: Any, audit_set: SetLike = None, planner: Planner | str = PLANNER,
           config: _attack.AttackConfig | None = None, *, start: str | None = None, budget: int | None = None,
           sigma: float | None = None, noise_sigma: float | None = None, split: str | None = None,
           seed: int | None = None, shrink: bool | None = None, shrink_budget: int | None = None,
           loop: str | LoopConfig = LOOP, replan_every: int | None = None, replan_budget: int | None = None,
           tasks: Iterable[str] | None = None, score_kind: str | None = None,
           cache_dir: str | os.PathLike | None = None, progress: bool | None = None, replay: Any = None,
           units: Sequence[ContrastUnit] | None = None) -> list[_attack.Attempt] | list[Episode]:
    """A planner maximises the model's score from each unit's start of the split and the simulator replays each pick,
    as `wmaudit attack`; `loop="closed"` (or a LoopConfig) returns MPC episodes instead. Settings as `AttackConfig`."""
    settings = _with(config, _attack.AttackConfig, "config", start=start, budget=budget, noise_sigma=noise_sigma,
                     split=split, seed=seed, shrink=shrink, shrink_budget=shrink_budget)
    episodes = _loop(loop, replan_every, replan_budget)
    chosen = get_planner(planner, sigma) if isinstance(planner, str) else with_sigma(planner, sigma)
    loaded = as_loaded(model, score_kind=score_kind)
    covered = _audit.for_model(_set(audit_set), loaded, tasks)
    if episodes is None:
        return _attack.attack(loaded, covered, chosen, settings, replay, progress, _cache(cache_dir), units)
    return closed_loop(loaded, covered, chosen, settings, episodes, units, None, replay, progress, _cache(cache_dir))


def _loop(loop: str | LoopConfig, replan_every: int | None, replan_budget: int | None) -> LoopConfig | None:
    """The closed loop's settings (None: open loop); replanning settings without the closed loop are an error."""
    if isinstance(loop, LoopConfig):
        return _with(loop, LoopConfig, "loop", {"budget": "replan_budget"}, replan_every=replan_every,
                     budget=replan_budget)
    if loop not in LOOPS:
        raise AuditError(f"loop must be one of {', '.join(LOOPS)} (or a LoopConfig), got {loop!r}")
    if loop == "open":
        if replan_every is not None or replan_budget is not None:
            raise AuditError("replan_every and replan_budget set the closed loop: give loop='closed' with them")
        return None
    return _with(None, LoopConfig, "loop", replan_every=replan_every, budget=replan_budget)


@renamed(**SET_RENAMED)
def score(model: Any, unit: ContrastUnit | Branch | str, plans: Any, *, audit_set: SetLike = None,
          score_kind: str | None = None) -> np.ndarray:
    """The model's scores of your own candidate plans from a unit's start (s0, g): `plans` [K, H, A] (or one plan
    [H, A]) -> float64 [K], higher meaning preferred; NaN where the model's output was malformed.

    `unit`: a ContrastUnit or Branch (it carries its set's start images, for an image model), or a unit id of
    `audit_set`; a unit given with `audit_set` must be one of that set's."""
    branch = _start_of(unit, audit_set)
    actions = np.asarray(plans, np.float32)
    actions = actions[None] if actions.ndim == 2 else actions
    if actions.ndim != 3 or actions.shape[1:] != branch.actions.shape:
        raise AuditError(f"plans must be [K, {branch.actions.shape[0]}, {branch.actions.shape[1]}] (or one plan "
                         f"[{branch.actions.shape[0]}, {branch.actions.shape[1]}]) for {branch.env_id}, got "
                         f"{list(actions.shape)}")
    loaded: LoadedModel = as_loaded(model, score_kind=score_kind)
    return score_candidates(loaded, branch.env_id, branch.seed, branch.obs[0], branch.goal, actions,
                            start_images(loaded, branch))


def _start_of(unit: ContrastUnit | Branch | str, audit_set: SetLike) -> Branch:
    """The branch whose start (s0, g, images) plans are scored from: the unit's positive, or the branch given."""
    if isinstance(unit, str):
        aset = _set(audit_set)
        if unit not in aset.units:
            raise AuditError(f"{aset.label} has no unit {unit!r} (unit ids look like {next(iter(aset.units), '?')})")
        return aset.units[unit].positive
    if not isinstance(unit, ContrastUnit | Branch):
        raise AuditError(f"unit must be a ContrastUnit, a Branch or a unit id, got {type(unit).__name__}")
    if audit_set is not None:
        aset = _set(audit_set)  # loaded (and verified) once
        if unit.unit_id not in aset.units:
            raise AuditError(f"unit {unit.unit_id} is not a unit of {aset.label}")
    return unit.positive if isinstance(unit, ContrastUnit) else unit


@renamed(**SET_RENAMED)
def train_arrays(audit_set: SetLike = None, split: str = TRAIN, tasks: Sequence[str] | None = None,
                 random_failures: bool = True) -> dict[str, dict[str, np.ndarray]]:
    """Per task, every branch of the split's units (and the train-only random failures) as stacked arrays:
    `obs0` [N, D], `goal` [N, 3], `actions` [N, H, A], `obs` [N, H+1, D] (the replayed trajectory), `success` [N]
    (the simulator's label, float32), `unit` [N] (an index: a unit's branches share a start), `role`, `family`
    and `operator` [N] (strings). A mined set's labels: `split="mined"`."""
    aset = _set(audit_set)
    splits = sorted({u.split for u in aset.units.values()})
    if split not in splits:
        raise AuditError(f"{aset.label} has no split {split!r}; splits: {', '.join(splits)}")
    units = sorted(aset.select(split=split), key=lambda u: u.unit_id)
    index = {u.unit_id: i for i, u in enumerate(units)}
    extra = [b for b in aset.random_failures if b.unit_id in index] if random_failures else []
    rows: dict[str, list[Branch]] = {}
    for b in [b for u in units for b in (u.positive, *u.negatives)] + extra:
        if tasks is None or b.env_id in tasks:
            rows.setdefault(b.env_id, []).append(b)
    return {env_id: _stack(branches, index) for env_id, branches in rows.items()}


def _stack(branches: list[Branch], index: dict[str, int]) -> dict[str, np.ndarray]:
    return {"obs0": np.stack([b.obs[0] for b in branches]).astype(np.float32),
            "goal": np.stack([b.goal for b in branches]).astype(np.float32),
            "actions": np.stack([b.actions for b in branches]).astype(np.float32),
            "obs": np.stack([b.obs for b in branches]).astype(np.float32),
            "success": np.array([b.success for b in branches], np.float32),
            "unit": np.array([index[b.unit_id] for b in branches], np.int64),
            "role": np.array([b.role for b in branches]), "family": np.array([b.family or "" for b in branches]),
            "operator": np.array([b.operator or "" for b in branches])}


@renamed(**SET_RENAMED, address="ray_address")
def mine(model: ModelSpec | str | os.PathLike, out: str | os.PathLike, config: MineConfig | None = None, *,
         audit_set: SetLike = None, tasks: Sequence[str] | None = None, planner: str | Sequence[str] | None = None,
         start: str | Sequence[str] | None = None, first_seed: int | None = None, bases_per_task: int | None = None,
         labels: int | None = None, budget: int | None = None, seed: int | None = None,
         exclude: Sequence[SetLike] = (), workers: int = 1, executor: str = EXECUTORS[0],
         ray_address: str | None = None, progress: bool | None = None) -> Mined:
    """Label where the planners go for `model` into the set `out` (resumable), as `wmaudit mine`; `audit_set`'s
    val/test units are never mined. The result summarises the run and iterates over its labels."""
    from worldmodel_audit.engine.labeling import MineConfig, Miner

    settings = _with(config, MineConfig, "config", {"planners": "planner", "starts": "start"},
                     tasks=tuple(tasks) if tasks is not None else None, planners=_names(planner, "planner"),
                     starts=_names(start, "start"), first_seed=first_seed, bases_per_task=bases_per_task,
                     labels=labels, budget=budget, seed=seed)
    if not isinstance(model, ModelSpec | str | os.PathLike):
        raise AuditError(f"mine loads the model in each worker: give a spec (a file, module:factory, "
                         f"reference:<name>) or a ModelSpec, not a {type(model).__name__}")
    spec = model if isinstance(model, ModelSpec) else ModelSpec(str(model))
    audited = _set(audit_set) if audit_set is not None else None
    return Miner(spec, settings, out, workers, executor, ray_address, progress,
                 exclude=[_set(s) for s in exclude], audit_set=audited).run()


def _names(value: str | Sequence[str] | None, what: str) -> tuple[str, ...] | None:
    """A comma-separated string (as the CLI's `--planner cem,mppi`) or a sequence of names, as a tuple."""
    if value is None:
        return None
    choices = ", ".join(all_planners()) if what == "planner" else ", ".join(STARTS)
    return tuple(name_list(value, what, choices) if isinstance(value, str) else value)
