"""Per-process plugin state: the audit set, the model and the audit result, each computed once; marker names."""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from functools import cached_property
from typing import Any

import pytest

from pytest_plugin.options import YIELDED, AuditConfig, setting

SEARCH_STATS = "worldmodel_audit_search"


class Session:
    """Per-process lazy state: the settings, the loaded set, the model and the audit result (each computed once)."""

    def __init__(self, config: pytest.Config):
        self.config = config
        self._set: Any = None
        self._result: Any = None
        self._model: Any = None
        self._audited: Any = None
        self._error: str | None = None
        self.search_stats: list[dict[str, Any]] = []
        self._attempts: dict[tuple[str, str, str], Any] = {}
        self._episodes: dict[tuple[str, str, str], Any] = {}  # closed loop, (unit, planner, start)
        self._oracles: dict[str, list[Any]] = {}  # the oracle planner's runs over the split, per planner
        self._counterexamples: tuple[list[Any], list[Any]] | None = None  # (the model's own, other models')
        self._rechecks: dict[str, str | None] = {}  # a saved counterexample's test id -> why it still fails
        self.broken: str | None = None  # the message of a model that raised while scoring (a usage error)
        self.broken_shown = False  # pytest itself prints that message (a usage error or the stop banner)

    @cached_property
    def cfg(self) -> AuditConfig:
        """The settings, resolved on first use (only an audit reads the library's defaults)."""
        return AuditConfig.from_pytest(self.config)

    @property
    def auditing(self) -> bool:
        """A model was given (command line or ini), and `--world-model` is ours: this run audits it."""
        if "--world-model" in self.config.stash.get(YIELDED, frozenset()):
            return False
        return bool(setting(self.config, "world_model"))

    def pytest_runtest_logreport(self, report: pytest.TestReport) -> None:
        """Collect the search tests' statistics (under xdist they arrive on the workers' reports)."""
        if report.when == "call":
            self.search_stats += [json.loads(value) for name, value in report.user_properties if name == SEARCH_STATS]

    @property
    def model(self) -> Any:
        """The loaded model (None before `load_inputs`)."""
        return self._model

    def audit_set(self) -> Any:
        if self._set is None:
            from worldmodel_audit.dataset.format import load

            # Content and data hashes checked; an unchanged set is hashed once (a stamp in the cache folder).
            self._set = user_error(load, self.cfg.set_path(), True, self.cfg.stamp_path())
        return self._set

    def load_inputs(self) -> None:
        """Load the set and the model once, at start-up: bad input is one usage error, not a failure per test."""
        from worldmodel_audit.core.errors import AuditError, with_hint
        from worldmodel_audit.models.spec import load_model

        try:
            self._model = load_model(self.cfg.world_model, self.cfg.model_class, dict(self.cfg.model_args),
                                     self.cfg.timeout, self.cfg.model_score_kind, self.cfg.model_tasks)
        except AuditError as exc:
            raise pytest.UsageError(f"worldmodel-audit: {with_hint(str(exc))}") from None
        try:
            self.audit_set()
        except pytest.fail.Exception as exc:
            raise pytest.UsageError(str(exc)) from None
        from worldmodel_audit.evaluation.audit import check_split, for_model

        try:
            self._audited = for_model(self._set, self._model, self.cfg.tasks)
            check_split(self._audited, self.cfg.split)
            self._check_planners()
        except AuditError as exc:
            raise pytest.UsageError(f"worldmodel-audit: {exc}") from None

    def corpus_split(self) -> tuple[list[Any], list[Any]]:
        """(the model's own saved counterexamples, other models'), read once at start-up, before this run saves
        any; a malformed file is one usage error."""
        if self._counterexamples is None:
            from worldmodel_audit.core.errors import AuditError
            from worldmodel_audit.store import corpus

            if self._model is None:
                self.load_inputs()
            try:
                self._counterexamples = corpus.split_by_model(self.cfg.corpus_path(), self._model)
            except AuditError as exc:
                raise pytest.UsageError(f"worldmodel-audit: {exc}") from None
        return self._counterexamples

    def counterexamples(self) -> list[Any]:
        """The regression suite: this model's saved counterexamples, less those this run's planner attack retries."""
        return [cx for cx in self.corpus_split()[0] if not self.owned_by_attack(cx)]

    def transfer_counterexamples(self) -> list[Any]:
        """The transfer suite: other models' saved counterexamples (none without --audit-transfer)."""
        return self.corpus_split()[1] if self.cfg.transfer else []

    def owned_by_attack(self, cx: Any) -> bool:
        """A saved planner pick that this run's planner attack retries on its unit (same planner, start, attack
        settings and loop): that attack test is its one test, so one exploit fails once."""
        from dataclasses import asdict

        from worldmodel_audit.planning.closed_loop import CLOSED_LOOP_KEY

        planner, start = cx.extra.get("planner"), cx.extra.get("start")
        if not cx.from_planner or not isinstance(planner, dict) or start not in self.cfg.planner_starts:
            return False
        if planner.get("name") not in {user_error(_planner_name, p) for p in self.cfg.planners}:
            return False
        loop = cx.extra.get(CLOSED_LOOP_KEY)
        if (self.cfg.loop == "closed") != isinstance(loop, dict) or (
                isinstance(loop, dict) and loop.get("replan_every") != self.cfg.replan_every):
            return False
        units = {u.unit_id for u in self.audited_set().select(split=self.cfg.split)}
        return cx.unit_id in units and cx.extra.get("attack") == asdict(self.cfg.attack_config(start))

    def recheck_failure(self, cx: Any) -> str | None:
        """Why a saved counterexample still fails the model under test (None: fixed), replayed once per process."""
        from pytest_plugin.recheck import failure_of

        if cx.test_id not in self._rechecks:
            self._rechecks[cx.test_id] = user_error(failure_of, cx, self.result())
        return self._rechecks[cx.test_id]

    def regression_gate(self) -> Any:
        """The `regressions` gate: how many of this model's saved counterexamples still fail, of how many."""
        return self._corpus_gate("regressions", "saved counterexamples of this model still failing",
                                 self.counterexamples())

    def transfer_gate(self) -> Any:
        """The `transfer` gate (--audit-transfer): how many other models' counterexamples fool this one."""
        return self._corpus_gate("transfer", "other models' counterexamples failing this one (transfer)",
                                 self.transfer_counterexamples())

    def _corpus_gate(self, name: str, label: str, cxs: list[Any]) -> Any:
        from worldmodel_audit.evaluation.verdict import AT_MOST, Gate

        failing = [cx.test_id for cx in cxs if self.recheck_failure(cx)]
        shown = f": {', '.join(failing[:5])}{', ...' if len(failing) > 5 else ''}" if failing else ""
        return Gate(name, label, float(len(failing)), 0.0, AT_MOST, gate_on=self.cfg.gate_on,
                    detail=f" (of {len(cxs)}, corpus {self.cfg.corpus_path()}){shown}")

    def search_gate(self) -> list[Any]:
        """With --audit-search, the `search` gate: the new verified false successes its tests found (none where no
        search test ran)."""
        from worldmodel_audit.evaluation.verdict import AT_MOST, Gate

        if not self.cfg.search or not self.search_stats:
            return []
        found = sum(s["found"] for s in self.search_stats)
        unverified = sum(s.get("unverified", 0) for s in self.search_stats)
        problem = (f"unverified: {unverified} replays did not begin at their unit's recorded start" if unverified
                   else None)
        return [Gate("search", "new verified false successes found by search", float(found), 0.0, AT_MOST,
                     gate_on=self.cfg.gate_on, problem=problem,
                     detail=f" (over {len(self.search_stats)} (task, operator) cases)")]

    def corpus_gates(self) -> list[Any]:
        """The regression gate when the model has saved counterexamples, the transfer gate when asked for and
        other models have some (no gate where there is nothing to replay)."""
        try:
            regress = [self.regression_gate()] if self.counterexamples() else []
            transfer = [self.transfer_gate()] if self.transfer_counterexamples() else []
        except pytest.fail.Exception as exc:
            return [self._did_not_run("regressions", 0.0, exc, "saved counterexamples")]
        return [*regress, *transfer]

    def _check_planners(self) -> None:
        """Every --audit-planner exists, and one that needs action gradients gets a model that gives them."""
        from worldmodel_audit.core.errors import AuditError
        from worldmodel_audit.models.scoring import is_differentiable
        from worldmodel_audit.planning.planners import get_planner

        for name in self.cfg.planners:
            if get_planner(name).needs_gradient and not is_differentiable(self._model):
                raise AuditError(f"--audit-planner {name} needs action gradients, and {self._model.spec} gives none "
                                 "(score_and_grad); use cem, mppi or shooting")

    def audited_set(self) -> Any:
        """The set as audited: the tasks the model supports (and --audit-tasks asks for)."""
        if self._audited is None:
            self.load_inputs()
        return self._audited

    def result(self) -> Any:
        if not self.auditing:
            pytest.skip("needs a model to audit: run pytest with --world-model=SPEC")
        if self._error is not None:
            pytest.fail(self._error, pytrace=False)
        if self._result is None:
            from worldmodel_audit.core.errors import ModelError
            from worldmodel_audit.evaluation import audit
            from worldmodel_audit.models.scoring import score_audit_set

            if self._model is None:
                self.load_inputs()
            model = self._model
            try:
                scores = user_error(score_audit_set, model, self.audited_set(), self.cfg.cache_path())
                self._result = user_error(audit.evaluate, model, self.audited_set(), scores, self.cfg.split,
                                           self.cfg.beta, self.cfg.bounds(), self.cfg.gate_on)
            except pytest.fail.Exception as exc:
                self._error = str(exc)  # fail every later test the same way, without loading again
                raise
            except ModelError as exc:
                self._error = self.mark_broken(exc)
                raise
        return self._result

    def mark_broken(self, exc: Exception) -> str:
        """Note that the model raised while scoring; return the one message (with a hint) the run stops with."""
        from worldmodel_audit.core.errors import with_hint

        if self.broken is None:
            self.broken = (f"worldmodel-audit: {with_hint(str(exc))}\n(a model that raises is a usage error, not a "
                           "failed audit: the run stops here)")
        return self.broken

    def verdict(self) -> Any:
        """The run's one verdict: the audit's gates, the saved counterexamples' (`corpus_gates`) and, with
        --audit-planner, each attack's exploit-rate gate and its closed-loop and planning-gap gates (`loop_gates`)."""
        verdict = self.result().verdict().extended([*self.corpus_gates(), *self.search_gate()])
        if not self.cfg.planners:
            return verdict
        return verdict.extended([*self.attack_gates(), *self.loop_gates()])

    def attack_gates(self) -> list[Any]:
        """Each (planner, start) attack's exploit-rate gate; an attack that could not run fails its gate."""
        from worldmodel_audit.planning.attack import attack_verdict

        try:
            runs = list(self.attack_runs().values())
        except pytest.fail.Exception as exc:  # the attack could not run: its gate fails, saying why
            return [self._did_not_run("exploit_rate", self.cfg.max_exploit_rate, exc, "planner attack")]
        return list(attack_verdict(runs, self.cfg.max_exploit_rate, self.cfg.gate_on).gates)

    def loop_gates(self, only: tuple[str, str] | None = None) -> list[Any]:
        """Per (planner, start), or for `only` that one: the closed-loop failure gate with --audit-loop closed, the
        planning-gap gate with --audit-max-planning-gap; episodes and oracle runs come from the caches."""
        from worldmodel_audit.evaluation.verdict import run_gate_name
        from worldmodel_audit.planning.closed_loop import closed_loop_gate, planning_gap_gate
        from worldmodel_audit.planning.planners import get_planner

        cfg, gates = self.cfg, []
        for name, start in [only] if only else [(n, s) for n in cfg.planners for s in cfg.planner_starts]:
            label = user_error(get_planner, name).name
            if cfg.loop == "closed":
                try:
                    gates.append(closed_loop_gate(label, start, cfg.replan_every, self.episodes(name, start),
                                                  cfg.max_closed_loop_failure, cfg.gate_on))
                except pytest.fail.Exception as exc:
                    gates.append(self._did_not_run(run_gate_name("closed_loop_failure", label, start, cfg.replan_every),
                                                   cfg.max_closed_loop_failure, exc))
            if cfg.max_planning_gap is not None:
                try:
                    gates.append(planning_gap_gate(label, start, self.planning_gap(name, start), cfg.max_planning_gap,
                                                   cfg.gate_on))
                except pytest.fail.Exception as exc:
                    gates.append(self._did_not_run(run_gate_name("planning_gap", label, start), cfg.max_planning_gap,
                                                   exc))
        return gates

    def loop_docs(self) -> list[dict[str, Any]]:
        """The report's `closed_loop` entries, as `wmaudit attack --loop closed --oracle --json` writes them (none
        without --audit-loop closed or --audit-max-planning-gap)."""
        from worldmodel_audit.planning.closed_loop import run_doc, with_gap
        from worldmodel_audit.planning.oracle import SCORER

        cfg, docs = self.cfg, []
        closed = cfg.loop == "closed"
        if not closed and cfg.max_planning_gap is None:
            return docs
        for (name, start), (planner, config, attempts) in self.attack_runs().items():
            doc = run_doc(planner, config, attempts, cfg.loop_config() if closed else None,
                          self.episodes(name, start) if closed else [])
            if cfg.max_planning_gap is not None:
                doc = with_gap(doc, start, self.ceiling_runs(name, start), self.model_success(name, start), SCORER)
            docs.append(doc)
        return docs

    def _did_not_run(self, name: str, bound: float, exc: BaseException, label: str | None = None) -> Any:
        """A gate whose figures could not be computed: it fails, saying why."""
        from worldmodel_audit.evaluation.verdict import AT_MOST, Gate

        return Gate(name, label or name, None, bound, AT_MOST, gate_on=self.cfg.gate_on,
                    problem=f"did not run ({exc})")

    def planning_gap(self, planner: str, start: str) -> dict[str, Any]:
        """Oracle success minus the model's, paired over the split's units (closed loop with --audit-loop closed)."""
        from worldmodel_audit.planning.closed_loop import oracle_success, planning_gap

        model_ok = self.model_success(planner, start)
        return planning_gap(oracle_success(start, self.ceiling_runs(planner, start), model_ok), model_ok)

    def ceiling_runs(self, planner: str, start: str) -> list[Any]:
        """The oracle runs that set the ceiling from `start`: none from the warm start (a+ succeeds: it is 1)."""
        return self.oracle_runs(planner) if start != "warm" else []

    def attempt(self, unit: Any, planner: str, start: str) -> Any:
        """One unit attacked by one planner from one start, an exploit shrunk (once per process; the attack cache
        spans processes, so xdist workers and the controller share their attempts)."""
        from worldmodel_audit.planning.attack import cached_attempt
        from worldmodel_audit.planning.planners import get_planner
        from worldmodel_audit.sim.replay import replay_for

        key = (unit.unit_id, planner, start)
        if key not in self._attempts:
            result, aset = self.result(), self.audited_set()
            self._attempts[key] = user_error(
                cached_attempt, result.model, aset, unit, user_error(get_planner, planner),
                self.cfg.attack_config(start), replay_for(aset),
                self.cfg.cache_path())
        return self._attempts[key]

    def attack_runs(self) -> dict[tuple[str, str], tuple[Any, Any, list[Any]]]:
        """(planner, start) -> (planner, its attack config, the attempt on every unit of the split): what the
        exploit-rate gate and the report read."""
        from worldmodel_audit.planning.planners import get_planner

        units = sorted(self.audited_set().select(split=self.cfg.split), key=lambda u: u.unit_id)
        return {(name, start): (user_error(get_planner, name), self.cfg.attack_config(start),
                                [self.attempt(u, name, start) for u in units])
                for name in self.cfg.planners for start in self.cfg.planner_starts}


    def episode(self, unit: Any, planner: str, start: str) -> Any:
        """One unit's closed-loop episode (`--audit-loop closed`), once per process (the episode cache spans
        processes, so the controller's verdict reads what the xdist workers ran)."""
        from worldmodel_audit.planning.closed_loop import closed_loop
        from worldmodel_audit.planning.planners import get_planner

        key = (unit.unit_id, planner, start)
        if key not in self._episodes:
            self._episodes[key] = user_error(closed_loop, self.result().model, self.audited_set(),
                                             user_error(get_planner, planner), self.cfg.attack_config(start),
                                             self.cfg.loop_config(), [unit], None, None, None,
                                             self.cfg.cache_path())[0]
        return self._episodes[key]

    def episodes(self, planner: str, start: str) -> list[Any]:
        """The closed-loop episode of every unit of the split, in unit order."""
        units = sorted(self.audited_set().select(split=self.cfg.split), key=lambda u: u.unit_id)
        return [self.episode(u, planner, start) for u in units]

    def oracle_runs(self, planner: str) -> list[Any]:
        """The oracle planner over the split (cold start, the default oracle budget), from the per-set cache."""
        from worldmodel_audit.planning.oracle import oracle, oracle_config, oracle_planner
        from worldmodel_audit.planning.planners import get_planner

        if planner not in self._oracles:
            self._oracles[planner] = user_error(oracle, self.audited_set(),
                                                oracle_planner(user_error(get_planner, planner)),
                                                oracle_config(self.cfg.split, budget=self.cfg.oracle_budget), None,
                                                None, None, self.cfg.cache_path())
        return self._oracles[planner]

    def model_success(self, planner: str, start: str) -> dict[str, bool]:
        """The model's verified success per unit for one planner and start: its closed-loop episodes with
        `--audit-loop closed`, else its open-loop picks."""
        units = sorted(self.audited_set().select(split=self.cfg.split), key=lambda u: u.unit_id)
        if self.cfg.loop == "closed":
            rows = self.episodes(planner, start)
        else:
            rows = [self.attempt(u, planner, start) for u in units]
        return {r.unit_id: bool(r.sim_success) for r in rows if r.verified}


def _planner_name(spec: str) -> str:
    """A --audit-planner entry's planner name (`module:factory` -> the name it reports)."""
    from worldmodel_audit.planning.planners import get_planner

    return get_planner(spec).name


def user_error(fn: Any, *args: Any) -> Any:
    """Run a library call; its AuditError becomes one readable failure line (no INTERNALERROR, no traceback). A
    ModelError (the model raised while scoring) passes through: the plugin stops the run with a usage error."""
    from worldmodel_audit.core.errors import AuditError, ModelError

    try:
        return fn(*args)
    except ModelError:
        raise
    except AuditError as exc:
        pytest.fail(f"worldmodel-audit: {exc}", pytrace=False)


SESSION = pytest.StashKey[Session]()


def session_of(config: pytest.Config) -> Session:
    """This process's session state."""
    return config.stash[SESSION]


def is_worker(config: pytest.Config) -> bool:
    """Whether this process is an xdist worker (the controller, or the only process, summarises and reports)."""
    return hasattr(config, "workerinput")


def task_mark(env_id: str) -> str:
    """Marker name of a task: `StackCube-v1` -> `stackcube`."""
    return env_id.split("-")[0].lower()


def marker_names() -> list[str]:
    """A marker per registered task (built-in or plug-in) and per operator family."""
    from worldmodel_audit.interventions import FAMILIES
    from worldmodel_audit.tasks import all_tasks

    return [*FAMILIES, *dict.fromkeys(task_mark(env_id) for env_id in all_tasks())]


@contextmanager
def gate(cfg: AuditConfig) -> Iterator[None]:
    """An audit assertion: a failure fails the test, or, with --audit-report-only, is reported as xfailed."""
    try:
        yield
    except (AssertionError, pytest.fail.Exception) as exc:
        if not cfg.report_only:
            raise
        pytest.xfail(f"--audit-report-only: {exc}")


def check_gate(found: Any, audit_config: AuditConfig, request: Any, extra: str = "") -> None:
    """One gate of the run's verdict as a test: its figure, bound and interval as JUnit properties, failed when the
    verdict fails it."""
    request.node.user_properties.extend(found.properties())
    with gate(audit_config):
        if not found.passed:
            pytest.fail(found.line() + extra, pytrace=False)
