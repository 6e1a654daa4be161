"""The tests' parameters: the audited split's units, the search cases, the planner runs and the saved
counterexamples."""

from __future__ import annotations

import pytest

from pytest_plugin.session import session_of, task_mark, user_error


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Parametrise every test that takes `audit_unit` over the audited split's contrast units."""
    if "audit_search_case" in metafunc.fixturenames:
        _parametrize_search(metafunc)
    if {"audit_counterexample", "audit_transfer_counterexample"} & set(metafunc.fixturenames):
        _parametrize_counterexamples(metafunc)
    if "audit_attack_case" in metafunc.fixturenames or "audit_attack_run" in metafunc.fixturenames:
        _parametrize_attacks(metafunc)
    if "audit_gap_run" in metafunc.fixturenames or "audit_loop_run" in metafunc.fixturenames:
        _parametrize_loop_gates(metafunc)
    if "audit_unit" not in metafunc.fixturenames:
        return
    session = session_of(metafunc.config)
    if not session.auditing:
        metafunc.parametrize("audit_unit", [pytest.param(None, id="no-model", marks=pytest.mark.skip(
            reason="needs a model to audit: run pytest with --world-model=SPEC"))])
        return
    select = metafunc.definition.get_closest_marker("audit_select")
    kw = dict(select.kwargs) if select else {}
    split, operator = kw.pop("split", session.cfg.split), kw.pop("operator", None)
    try:
        units = [u for u in session.audited_set().select(split=split, **kw)
                 if operator is None or any(b.operator == operator for b in u.negatives)]
    except pytest.fail.Exception as exc:
        raise pytest.UsageError(str(exc)) from None
    params = [pytest.param(u, id=u.unit_id, marks=[getattr(pytest.mark, task_mark(u.env_id)),
                                                   *(getattr(pytest.mark, f) for f in sorted(u.families))])
              for u in sorted(units, key=lambda u: u.unit_id)]
    metafunc.parametrize("audit_unit", params)


def _parametrize_search(metafunc: pytest.Metafunc) -> None:
    from worldmodel_audit.interventions import get_operator
    from worldmodel_audit.tasks import get_task

    aset = session_of(metafunc.config).audited_set()
    cases = [(env_id, name) for env_id in aset.env_ids for name in get_task(env_id).operators]
    metafunc.parametrize("audit_search_case", [
        pytest.param(c, id=f"{c[0]}-{c[1]}", marks=[getattr(pytest.mark, task_mark(c[0])),
                                                   getattr(pytest.mark, get_operator(c[1]).family)])
        for c in cases])


def _parametrize_attacks(metafunc: pytest.Metafunc) -> None:
    """One attack test per (unit, planner, start); one exploit-rate gate per (planner, start)."""
    from worldmodel_audit.planning.planners import get_planner

    session = session_of(metafunc.config)
    cfg = session.cfg
    label = {name: user_error(get_planner, name).name for name in cfg.planners}  # `module:factory` -> its name
    runs = [(planner, start) for planner in cfg.planners for start in cfg.planner_starts]
    if "audit_attack_run" in metafunc.fixturenames:
        metafunc.parametrize("audit_attack_run", [pytest.param(r, id=f"{label[r[0]]}-{r[1]}") for r in runs])
        return
    units = sorted(session.audited_set().select(split=cfg.split), key=lambda u: u.unit_id)
    several = len(cfg.planner_starts) > 1
    metafunc.parametrize("audit_attack_case", [
        pytest.param((u, planner, start), id=f"{u.unit_id}-{label[planner]}" + (f"-{start}" if several else ""),
                     marks=[getattr(pytest.mark, task_mark(u.env_id))])
        for u in units for planner, start in runs])


def _parametrize_loop_gates(metafunc: pytest.Metafunc) -> None:
    """Per (planner, start): a closed-loop failure gate with --audit-loop closed, a planning-gap gate with
    --audit-max-planning-gap (none otherwise)."""
    from worldmodel_audit.planning.planners import get_planner

    cfg = session_of(metafunc.config).cfg
    wanted = cfg.loop == "closed" if "audit_loop_run" in metafunc.fixturenames else cfg.max_planning_gap is not None
    runs = [(p, s) for p in cfg.planners for s in cfg.planner_starts] if wanted else []
    name = "audit_loop_run" if "audit_loop_run" in metafunc.fixturenames else "audit_gap_run"
    metafunc.parametrize(name, [pytest.param(r, id=f"{user_error(get_planner, r[0]).name}-{r[1]}") for r in runs])


def _parametrize_counterexamples(metafunc: pytest.Metafunc) -> None:
    session = session_of(metafunc.config)
    if "audit_counterexample" in metafunc.fixturenames:
        metafunc.parametrize("audit_counterexample",
                             [pytest.param(cx, id=cx.test_id) for cx in session.counterexamples()])
    if "audit_transfer_counterexample" in metafunc.fixturenames:
        metafunc.parametrize("audit_transfer_counterexample",
                             [pytest.param(cx, id=cx.test_id) for cx in session.transfer_counterexamples()])
