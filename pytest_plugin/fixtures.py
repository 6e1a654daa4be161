"""The fixtures for custom suites: the settings, the audited set, the audit's result, the model and its scores."""

from __future__ import annotations

from typing import Any

import pytest

from pytest_plugin.options import AuditConfig
from pytest_plugin.session import session_of


def _audited(config: pytest.Config) -> Any:
    """This run's session; a test that needs an audit is skipped when no model was given."""
    session = session_of(config)
    if not session.auditing:
        pytest.skip("needs a model to audit: run pytest with --world-model=SPEC")
    return session


@pytest.fixture(scope="session")
def audit_config(pytestconfig: pytest.Config) -> AuditConfig:
    """The plugin's resolved settings (model spec, set, split, beta, bounds, report path)."""
    return _audited(pytestconfig).cfg


@pytest.fixture(scope="session")
def audit_set(pytestconfig: pytest.Config) -> Any:
    """The loaded, verified audit set, as audited: the tasks the model supports (`worldmodel_audit.AuditSet`)."""
    return _audited(pytestconfig).audited_set()


@pytest.fixture(scope="session")
def audit_result(pytestconfig: pytest.Config) -> Any:
    """The complete audit (`worldmodel_audit.AuditResult`): every branch scored, metrics on the split."""
    return session_of(pytestconfig).result()


@pytest.fixture(scope="session")
def world_model(audit_result: Any) -> Any:
    """The loaded model (`worldmodel_audit.models.scoring.LoadedModel`; `.model.score(batch)`)."""
    return audit_result.model


@pytest.fixture(scope="session")
def audit_scores(audit_result: Any) -> Any:
    """`audit_scores(branch) -> float`: the model's score of any branch of the set."""
    return audit_result.score_of


@pytest.fixture(scope="session")
def audit_metrics(audit_result: Any) -> dict[str, Any]:
    """The metrics on the audited split (keys as in the audit report's `metrics`, plus per_task/per_family)."""
    return audit_result.metrics


@pytest.fixture(scope="session")
def audit_units(audit_set: Any, audit_config: AuditConfig) -> Any:
    """`audit_units(task=None, family=None, split=<audited split>, operator=None)` -> list of contrast units."""

    def select(task: str | None = None, family: str | None = None, split: str | None = None,
               operator: str | None = None) -> list[Any]:
        return [u for u in audit_set.select(split=split or audit_config.split, task=task, family=family)
                if operator is None or any(b.operator == operator for b in u.negatives)]

    return select
