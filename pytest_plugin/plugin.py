"""pytest plugin: `pytest --world-model=SPEC` audits a planner-facing world model on an audit set.

Thin glue over `worldmodel_audit` (options, collection, fixtures, summary), which it imports lazily: a
pytest run that uses neither `--world-model` nor an audit fixture imports neither the library, torch nor
ManiSkill. With `--world-model` and no test paths it runs the built-in suite (`audit_suite.py`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

BUILTIN_SUITE = Path(__file__).with_name("audit_suite.py")
SEARCH_SUITE = Path(__file__).with_name("search_suite.py")
REGRESSION_SUITE = Path(__file__).with_name("regression_suite.py")
SEARCH_STATS = "worldmodel_audit_search"
# (option, ini name, default, help); command-line values win over ini values.
OPTIONS = (
    ("--world-model", "world_model", None, "model spec: checkpoint file, module:factory, file.py:factory, "
                                           "reference:<name>"),
    ("--audit-set", "audit_set", None, "audit set directory (default: the shipped reference set)"),
    ("--audit-split", "audit_split", "test", "split whose units are audited (default: test)"),
    ("--audit-beta", "audit_beta", "0.95", "validation-positive retention for the threshold (default: 0.95)"),
    ("--audit-max-pfpr", "audit_max_pfpr", "0.10", "bound on pFPR@βValTPR (default: 0.10)"),
    ("--audit-min-valid-ret", "audit_min_valid_ret", "0.80", "bound on ValidRet@βVal (default: 0.80)"),
    ("--audit-max-invalid-selection", "audit_max_invalid_selection", "0.10",
     "bound on the invalid-selection rate (default: 0.10)"),
    ("--audit-report", "audit_report", None, "write the audit report JSON here (same as wmaudit audit --json)"),
    ("--audit-cache-dir", "audit_cache_dir", None, "score cache directory (default: .wmaudit/cache)"),
    ("--audit-html", "audit_html", None, "write the self-contained HTML report here (same as wmaudit audit --html)"),
    ("--audit-search-budget", "audit_search_budget", "30",
     "simulator calls per (task, operator) search test (default: 30; shrinking may use as many again)"),
    ("--audit-search-mode", "audit_search_mode", "planner",
     "false success: q(a-) >= q(a+) (planner, default) or q(a-) >= tau_beta (threshold)"),
    ("--audit-corpus", "audit_corpus", None, "counterexample corpus (default: .wmaudit/counterexamples)"),
)


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("worldmodel-audit", "planner-facing world-model audit")
    for flag, ini, default, text in OPTIONS:
        group.addoption(flag, dest=ini, default=None, help=text)
        parser.addini(ini, text, default=default)
    group.addoption("--audit-search", dest="audit_search", action="store_true", default=False,
                    help="add one Hypothesis search test per (task, operator) for new verified false successes")


@dataclass(frozen=True)
class AuditConfig:
    """The plugin's settings, resolved from the command line and the ini file."""

    world_model: str | None
    audit_set: str | None
    split: str
    beta: float
    max_pfpr: float
    min_valid_ret: float
    max_invalid_selection: float
    report: str | None
    cache_dir: str | None
    html: str | None = None
    search: bool = False
    search_budget: int = 30
    search_mode: str = "planner"
    corpus: str | None = None

    @classmethod
    def from_pytest(cls, config: pytest.Config) -> AuditConfig:
        v = {ini: config.getoption(ini) or config.getini(ini) or None for _, ini, _, _ in OPTIONS}
        try:
            cfg = cls(v["world_model"], v["audit_set"], v["audit_split"] or "test", float(v["audit_beta"]),
                      float(v["audit_max_pfpr"]), float(v["audit_min_valid_ret"]),
                      float(v["audit_max_invalid_selection"]), v["audit_report"], v["audit_cache_dir"],
                      v["audit_html"], bool(config.getoption("audit_search")), int(v["audit_search_budget"]),
                      v["audit_search_mode"] or "planner", v["audit_corpus"])
        except ValueError as exc:
            raise pytest.UsageError(f"worldmodel-audit: bad option value ({exc})") from exc
        if cfg.search_mode not in ("planner", "threshold") or cfg.search_budget < 1:
            raise pytest.UsageError("worldmodel-audit: --audit-search-mode is planner or threshold, "
                                    "--audit-search-budget at least 1")
        return cfg

    def bounds(self) -> Any:
        from worldmodel_audit.evaluation.audit import Bounds

        return Bounds(self.max_pfpr, self.min_valid_ret, self.max_invalid_selection)

    def set_path(self) -> Path:
        from worldmodel_audit.dataset.format import REFERENCE_SET

        return Path(self.audit_set) if self.audit_set else REFERENCE_SET

    def cache_path(self) -> Path:
        from worldmodel_audit.models.scoring import default_cache_dir

        return Path(self.cache_dir) if self.cache_dir else default_cache_dir()

    def corpus_path(self) -> Path:
        return Path(self.corpus) if self.corpus else Path(".wmaudit/counterexamples")

    def has_corpus(self) -> bool:
        path = self.corpus_path()
        return path.is_dir() and any(not p.name.startswith(".") for p in path.glob("*.json"))


class _Session:
    """Per-process lazy state: the loaded set, the model and the audit result (each computed once)."""

    def __init__(self, cfg: AuditConfig):
        self.cfg = cfg
        self._set: Any = None
        self._result: Any = None
        self._error: str | None = None
        self.search_stats: list[dict[str, Any]] = []

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        """Collect the search tests' statistics (under xdist they arrive on the workers' reports)."""
        if report.when == "call":
            self.search_stats += [value for name, value in report.user_properties if name == SEARCH_STATS]

    def audit_set(self) -> Any:
        if self._set is None:
            from worldmodel_audit.dataset.format import load

            # Content hash checked; trajectories are read lazily (`wmaudit verify` checks every data hash).
            self._set = _user_error(load, self.cfg.set_path(), False)
        return self._set

    def result(self) -> Any:
        if self._error is not None:
            pytest.fail(self._error, pytrace=False)
        if self._result is None:
            from worldmodel_audit.evaluation import audit
            from worldmodel_audit.models.scoring import score_audit_set
            from worldmodel_audit.models.spec import load_model

            if not self.cfg.world_model:
                pytest.fail("this test needs a model: run pytest with --world-model=SPEC", pytrace=False)
            try:
                model = _user_error(load_model, self.cfg.world_model)
                scores = _user_error(score_audit_set, model, self.audit_set(), self.cfg.cache_path())
                self._result = _user_error(audit.evaluate, model, self.audit_set(), scores, self.cfg.split,
                                           self.cfg.beta, self.cfg.bounds())
            except pytest.fail.Exception as exc:
                self._error = str(exc)  # fail every later test the same way, without loading again
                raise
        return self._result


def _user_error(fn: Any, *args: Any) -> Any:
    """Run a library call; its AuditError becomes one readable failure line (no INTERNALERROR, no traceback)."""
    from worldmodel_audit.errors import AuditError

    try:
        return fn(*args)
    except AuditError as exc:
        pytest.fail(f"worldmodel-audit: {exc}", pytrace=False)


_SESSION = pytest.StashKey[_Session]()


def _session(config: pytest.Config) -> _Session:
    return config.stash[_SESSION]


def pytest_configure(config: pytest.Config) -> None:
    cfg = AuditConfig.from_pytest(config)
    config.stash[_SESSION] = _Session(cfg)
    config.pluginmanager.register(config.stash[_SESSION], "worldmodel-audit-session")
    # ManiSkill 3.0.1 passes numpy arrays through torch in a way numpy 2 deprecates, on every step; not ours to fix.
    config.addinivalue_line("filterwarnings", "ignore:__array_wrap__ must accept context:DeprecationWarning")
    config.addinivalue_line("markers", "audit_select(task=None, family=None, split=None): restrict the units an "
                                       "`audit_unit` test is parametrised over")
    if cfg.world_model and config.args_source != pytest.Config.ArgsSource.ARGS:
        config.args = [str(BUILTIN_SUITE)]
        if cfg.has_corpus() and not cfg.search:
            config.args.append(str(REGRESSION_SUITE))  # saved counterexamples: regression tests, no search
    if cfg.world_model and cfg.search:
        config.args += [str(REGRESSION_SUITE)] * cfg.has_corpus() + [str(SEARCH_SUITE)]
    if cfg.world_model:
        from worldmodel_audit.interventions import FAMILIES

        for name in (*FAMILIES, *_TASK_MARKS):
            config.addinivalue_line("markers", f"{name}: audit units of this task or family")


_TASK_MARKS = ("pickcube", "stackcube", "pushcube")


def task_mark(env_id: str) -> str:
    """Marker name of a task: `StackCube-v1` -> `stackcube`."""
    return env_id.split("-")[0].lower()


def pytest_generate_tests(metafunc: pytest.Metafunc) -> None:
    """Parametrise every test that takes `audit_unit` over the audited split's contrast units."""
    if "audit_search_case" in metafunc.fixturenames:
        _parametrize_search(metafunc)
    if "audit_counterexample" in metafunc.fixturenames:
        _parametrize_counterexamples(metafunc)
    if "audit_unit" not in metafunc.fixturenames:
        return
    session = _session(metafunc.config)
    select = metafunc.definition.get_closest_marker("audit_select")
    kw = dict(select.kwargs) if select else {}
    split = kw.pop("split", session.cfg.split)
    try:
        units = session.audit_set().select(split=split, **kw)
    except pytest.fail.Exception as exc:
        raise pytest.UsageError(str(exc)) from None
    params = [pytest.param(u, id=u.unit_id, marks=[getattr(pytest.mark, task_mark(u.env_id)),
                                                   *(getattr(pytest.mark, f) for f in sorted(u.families))])
              for u in sorted(units, key=lambda u: u.unit_id)]
    metafunc.parametrize("audit_unit", params)


def _parametrize_search(metafunc: pytest.Metafunc) -> None:
    from worldmodel_audit.interventions import get_operator
    from worldmodel_audit.tasks import get_task

    aset = _session(metafunc.config).audit_set()
    cases = [(env_id, name) for env_id in aset.env_ids for name in get_task(env_id).operators]
    metafunc.parametrize("audit_search_case", [
        pytest.param(c, id=f"{c[0]}-{c[1]}", marks=[getattr(pytest.mark, task_mark(c[0])),
                                                   getattr(pytest.mark, get_operator(c[1]).family)])
        for c in cases])


def _parametrize_counterexamples(metafunc: pytest.Metafunc) -> None:
    from worldmodel_audit.search import corpus

    cfg = _session(metafunc.config).cfg
    try:
        cxs = corpus.distinct(corpus.load(cfg.corpus_path()))
    except Exception as exc:
        raise pytest.UsageError(f"worldmodel-audit: {exc}") from None
    metafunc.parametrize("audit_counterexample", [pytest.param(cx, id=cx.test_id) for cx in cxs])


@pytest.hookimpl(tryfirst=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Saved counterexamples run first: they are cheap, and a regression should show before a new search."""
    items.sort(key=lambda item: getattr(item, "originalname", "") != "test_counterexample")


# ---- fixtures for custom suites ----------------------------------------------------------------


@pytest.fixture(scope="session")
def audit_config(pytestconfig: pytest.Config) -> AuditConfig:
    """The plugin's resolved settings (model spec, set, split, beta, bounds, report path)."""
    return _session(pytestconfig).cfg


@pytest.fixture(scope="session")
def audit_set(pytestconfig: pytest.Config) -> Any:
    """The loaded, validated audit set (`worldmodel_audit.dataset.format.AuditSet`)."""
    return _session(pytestconfig).audit_set()


@pytest.fixture(scope="session")
def audit_result(pytestconfig: pytest.Config) -> Any:
    """The complete audit (`worldmodel_audit.evaluation.audit.AuditResult`): every branch scored, metrics on the split."""
    return _session(pytestconfig).result()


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
    """`audit_units(task=None, family=None, split=<audited split>)` -> list of contrast units."""

    def select(task: str | None = None, family: str | None = None, split: str | None = None) -> list[Any]:
        return audit_set.select(split=split or audit_config.split, task=task, family=family)

    return select


# ---- summary and report (the controller under xdist, or the only process) -----------------------


def _is_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def _final_result(config: pytest.Config) -> tuple[Any, str | None]:
    try:
        return _session(config).result(), None
    except pytest.fail.Exception as exc:
        return None, str(exc)


def pytest_terminal_summary(terminalreporter: Any, config: pytest.Config) -> None:
    cfg = _session(config).cfg
    if not cfg.world_model or _is_worker(config):
        return
    from worldmodel_audit.evaluation.audit import table_row

    result, error = _final_result(config)
    terminalreporter.section("worldmodel-audit")
    if error:
        terminalreporter.write_line(error)
        return
    terminalreporter.write_line(table_row(result))
    failures = result.failures()
    terminalreporter.write_line("PASS: every bound holds" if not failures else "FAIL: " + "; ".join(failures))
    stats = _session(config).search_stats
    if stats:
        calls, vacuous, found = (sum(s[k] for s in stats) for k in ("sim_calls", "vacuous", "found"))
        terminalreporter.write_line(
            f"search: {len(stats)} (task, operator) cases, {calls} simulator calls, {vacuous} candidates still "
            f"succeeded (not negatives), {found} verified false successes; corpus {cfg.corpus_path()}")


def pytest_sessionfinish(session: pytest.Session) -> None:
    config = session.config
    cfg = _session(config).cfg
    if not (cfg.world_model and (cfg.report or cfg.html)) or _is_worker(config):
        return
    result, _ = _final_result(config)  # a failed audit has no report; the summary already said why
    if result is None:
        return
    if cfg.report:
        from worldmodel_audit.evaluation.audit import report_json
        from worldmodel_audit.fileio import write_json

        write_json(cfg.report, report_json(result))
    if cfg.html:
        from worldmodel_audit.present import report
        from worldmodel_audit.search import corpus

        report.write_html(result, cfg.html, corpus.distinct(corpus.load(cfg.corpus_path())))
