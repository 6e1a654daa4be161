"""The library from a notebook: audit, attack and score a live model object, and read the train split as arrays.

Every function takes the model as a spec string (`reference:<name>`, a file, `file.py:factory`), a `LoadedModel`,
or a live object: a `torch.nn.Module` whose `forward` takes the Batch's arrays by name (`obs0`, `goal`, `actions`,
...), or anything with `score(batch) -> scores [B]` (`worldmodel_audit.WorldModel`).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import SPLIT
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import REFERENCE_SET, AuditSet, Branch, ContrastUnit, load
from worldmodel_audit.evaluation import audit as _audit
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_candidates, score_kind_hint, start_images
from worldmodel_audit.models.spec import as_loaded
from worldmodel_audit.planning import attack as _attack
from worldmodel_audit.planning.planners import Planner, get_planner

SetLike = AuditSet | str | Path | None


def _set(aset: SetLike) -> AuditSet:
    """An AuditSet as given, or loaded (verified) from a path; None: the shipped reference set."""
    return aset if isinstance(aset, AuditSet) else load(aset or REFERENCE_SET)


def audit(model: Any, set_path: SetLike = None, split: str = SPLIT, *, score_kind: str | None = None,
          **options: Any) -> _audit.AuditResult:
    """Score the set with the model and evaluate the split (`options`: beta, bounds, cache_dir, tasks, as
    `evaluation.audit.run`); a probability model whose scores look like a planner objective gets a warning."""
    loaded = as_loaded(model, score_kind=score_kind)
    aset = set_path.path if isinstance(set_path, AuditSet) else set_path
    result = _audit.run(loaded, aset, split=split, **options)
    hint = score_kind_hint(result.model, result.scores)
    if hint:
        warnings.warn(hint, RuntimeWarning, stacklevel=2)
    return result


def attack(model: Any, aset: SetLike = None, planner: Planner | str = "cem",
           config: _attack.AttackConfig | None = None, *, tasks: Iterable[str] | None = None,
           score_kind: str | None = None, **options: Any) -> list[_attack.Attempt]:
    """A planner (a name or a Planner) maximises the model's score from every unit's start of the split; each pick
    is replayed in the simulator (`options`: replay, progress, cache_dir, units, as `planning.attack.attack`)."""
    loaded = as_loaded(model, score_kind=score_kind)
    covered = _audit.for_model(_set(aset), loaded, tasks)
    chosen = get_planner(planner) if isinstance(planner, str) else planner
    return _attack.attack(loaded, covered, chosen, config or _attack.AttackConfig(), **options)


def score(model: Any, unit: ContrastUnit | Branch, plans: Any) -> np.ndarray:
    """The model's scores of your own candidate plans from a unit's start (s0, g): `plans` [K, H, A] (or one plan
    [H, A]) -> float64 [K], higher meaning preferred; NaN where the model's output was malformed."""
    branch = unit.positive if isinstance(unit, ContrastUnit) else unit
    actions = np.asarray(plans, np.float32)
    actions = actions[None] if actions.ndim == 2 else actions
    if actions.ndim != 3 or actions.shape[1:] != branch.actions.shape:
        raise AuditError(f"plans must be [K, {branch.actions.shape[0]}, {branch.actions.shape[1]}] (or one plan "
                         f"[{branch.actions.shape[0]}, {branch.actions.shape[1]}]) for {branch.env_id}, got "
                         f"{list(actions.shape)}")
    loaded: LoadedModel = as_loaded(model)
    return score_candidates(loaded, branch.env_id, branch.seed, branch.obs[0], branch.goal, actions,
                            start_images(loaded, branch))


def train_arrays(aset: SetLike = None, split: str = "train", tasks: Sequence[str] | None = None,
                 random_failures: bool = True) -> dict[str, dict[str, np.ndarray]]:
    """Per task, every branch of the split's units (and the train-only random failures) as stacked arrays:
    `obs0` [N, D], `goal` [N, 3], `actions` [N, H, A], `obs` [N, H+1, D] (the replayed trajectory), `success` [N]
    (the simulator's label, float32), `unit` [N] (an index: a unit's branches share a start), `role`, `family`
    and `operator` [N] (strings)."""
    aset = _set(aset)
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
