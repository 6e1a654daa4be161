"""worldmodel-audit: property tests for planner-facing world models at the local action boundary.

The public API, re-exported from the modules that define it. Names are imported on first use, so
`import worldmodel_audit` stays cheap and never imports torch, ManiSkill or Hypothesis by itself::

    import worldmodel_audit as wma

    aset = wma.load_audit_set()                      # the shipped reference set
    result = wma.audit("reference:rssm-lite-pairwise-rank", audit_set=aset, max_pfpr=0.1)  # or a live model object
    print(result.metrics.pfpr, result.passed)
    wma.score(my_model, aset.select(split="test")[0], my_plans)   # scores of your own plans [K, H, A]
    wma.attack(my_model, planner="cem", budget=129)  # the CLI's flags as keywords; the set is `audit_set` everywhere
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from worldmodel_audit.core.version import __version__

# name -> (module, attribute in it); the module alone for a submodule re-exported as a namespace
_EXPORTS: dict[str, tuple[str, str | None]] = {
    "AuditError": ("worldmodel_audit.core.errors", "AuditError"),
    "AuditSetError": ("worldmodel_audit.core.errors", "AuditSetError"),
    "SimulatorUnavailable": ("worldmodel_audit.core.errors", "SimulatorUnavailable"),
    "AuditSet": ("worldmodel_audit.dataset.format", "AuditSet"),
    "Branch": ("worldmodel_audit.dataset.format", "Branch"),
    "ContrastUnit": ("worldmodel_audit.dataset.format", "ContrastUnit"),
    "REFERENCE_SET": ("worldmodel_audit.dataset.format", "REFERENCE_SET"),
    "load_audit_set": ("worldmodel_audit.dataset.format", "load"),
    "BuildConfig": ("worldmodel_audit.dataset.build", "BuildConfig"),
    "Builder": ("worldmodel_audit.dataset.build", "Builder"),
    "build": ("worldmodel_audit.dataset.build", "build"),
    "add_observations": ("worldmodel_audit.dataset.add_observations", "add_observations"),
    "verify": ("worldmodel_audit.dataset.verify", "verify"),
    "Batch": ("worldmodel_audit.models.protocol", "Batch"),
    "WorldModel": ("worldmodel_audit.models.protocol", "WorldModel"),
    "LoadedModel": ("worldmodel_audit.models.protocol", "LoadedModel"),
    "load_model": ("worldmodel_audit.models.spec", "load_model"),
    "score_audit_set": ("worldmodel_audit.models.scoring", "score_audit_set"),
    "Bounds": ("worldmodel_audit.evaluation.audit", "Bounds"),
    "AuditResult": ("worldmodel_audit.evaluation.audit", "AuditResult"),
    "AuditMetrics": ("worldmodel_audit.evaluation.audit", "AuditMetrics"),
    "audit": ("worldmodel_audit.api", "audit"),
    "score": ("worldmodel_audit.api", "score"),
    "train_arrays": ("worldmodel_audit.api", "train_arrays"),
    "assertions": ("worldmodel_audit.evaluation.assertions", None),
    "metrics": ("worldmodel_audit.evaluation.metrics", None),
    "search": ("worldmodel_audit.search", None),
    "SearchConfig": ("worldmodel_audit.search.operator_search", "SearchConfig"),
    "strategies": ("worldmodel_audit.search.strategies", None),
    "corpus": ("worldmodel_audit.store.corpus", None),
    "Planner": ("worldmodel_audit.planning.planners", "Planner"),
    "get_planner": ("worldmodel_audit.planning.planners", "get_planner"),
    "AttackConfig": ("worldmodel_audit.planning.attack", "AttackConfig"),
    "attack": ("worldmodel_audit.api", "attack"),
    "shrink_plan": ("worldmodel_audit.planning.plan_shrink", "shrink_plan"),
    "mine": ("worldmodel_audit.api", "mine"),
    "MineConfig": ("worldmodel_audit.engine.labeling", "MineConfig"),
    "Task": ("worldmodel_audit.tasks.base", "Task"),
    "get_task": ("worldmodel_audit.tasks.registry", "get_task"),
    "Operator": ("worldmodel_audit.interventions.operators", "Operator"),
    "get_operator": ("worldmodel_audit.interventions.registry", "get_operator"),
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str) -> Any:
    """Import a public name's defining module on first use (PEP 562)."""
    if name not in _EXPORTS:
        raise AttributeError(f"module 'worldmodel_audit' has no attribute {name!r}")
    module, attribute = _EXPORTS[name]
    value = import_module(module) if attribute is None else getattr(import_module(module), attribute)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(__all__)


if TYPE_CHECKING:  # what static type checkers and IDEs see
    from worldmodel_audit import search
    from worldmodel_audit.api import attack, audit, mine, score, train_arrays
    from worldmodel_audit.core.errors import AuditError, AuditSetError, SimulatorUnavailable
    from worldmodel_audit.dataset.add_observations import add_observations
    from worldmodel_audit.dataset.build import BuildConfig, Builder, build
    from worldmodel_audit.dataset.format import REFERENCE_SET, AuditSet, Branch, ContrastUnit
    from worldmodel_audit.dataset.format import load as load_audit_set
    from worldmodel_audit.dataset.verify import verify
    from worldmodel_audit.engine.labeling import MineConfig
    from worldmodel_audit.evaluation import assertions, metrics
    from worldmodel_audit.evaluation.audit import AuditMetrics, AuditResult, Bounds
    from worldmodel_audit.interventions.operators import Operator
    from worldmodel_audit.interventions.registry import get_operator
    from worldmodel_audit.models.protocol import Batch, LoadedModel, WorldModel
    from worldmodel_audit.models.scoring import score_audit_set
    from worldmodel_audit.models.spec import load_model
    from worldmodel_audit.planning.attack import AttackConfig
    from worldmodel_audit.planning.plan_shrink import shrink_plan
    from worldmodel_audit.planning.planners import Planner, get_planner
    from worldmodel_audit.search import strategies
    from worldmodel_audit.search.operator_search import SearchConfig
    from worldmodel_audit.store import corpus
    from worldmodel_audit.tasks.base import Task
    from worldmodel_audit.tasks.registry import get_task
