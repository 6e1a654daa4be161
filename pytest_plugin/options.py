"""The plugin's options (command line and ini) and the settings they resolve to; defaults come from the library."""

from __future__ import annotations

import argparse
import functools
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import pytest

# (option, ini name, name of its default in `worldmodel_audit.core.defaults` or None, help); command-line values win
# over ini values. Defaults are read from the library only when auditing, so an unrelated pytest run imports nothing.
OPTIONS = (
    ("--world-model", "world_model", None, "model spec: checkpoint file, module:factory, file.py:factory, "
                                           "reference:<name>"),
    ("--world-model-class", "world_model_class", None,
     "the torch class (module:Class or file.py:Class) a state-dict --world-model file's weights are loaded into"),
    ("--world-model-score-kind", "world_model_score_kind", None,
     "what the model's scores are, over its own declaration: probability (in [0, 1]) or objective (any real planner "
     "objective, e.g. a negative distance)"),
    ("--world-model-tasks", "world_model_tasks", None,
     "comma-separated env ids the model supports (in task_index order), over its own declaration"),
    ("--audit-set", "audit_set", None, "audit set directory (default: the shipped reference set)"),
    ("--audit-split", "audit_split", "SPLIT", "split whose units are audited"),
    ("--audit-tasks", "audit_tasks", None, "comma-separated env ids: audit only these tasks of the set "
                                           "(default: every task the model supports)"),
    ("--audit-beta", "audit_beta", "BETA", "validation-positive retention for the threshold"),
    ("--audit-max-pfpr", "audit_max_pfpr", "MAX_PFPR", "bound on pFPR@βValTPR"),
    ("--audit-min-valid-ret", "audit_min_valid_ret", "MIN_VALID_RET", "bound on ValidRet@βVal"),
    ("--audit-max-invalid-selection", "audit_max_invalid_selection", "MAX_INVALID_SELECTION",
     "bound on the invalid-selection rate"),
    ("--audit-report", "audit_report", None, "write the audit report JSON here (same as wmaudit audit --json)"),
    ("--audit-cache-dir", "audit_cache_dir", None,
     "score cache directory (default: $WMAUDIT_CACHE_DIR, else worldmodel_audit.core.defaults.CACHE_DIR)"),
    ("--audit-html", "audit_html", None, "write the self-contained HTML report here (same as wmaudit audit --html)"),
    ("--audit-search-budget", "audit_search_budget", "SEARCH_BUDGET",
     "simulator calls per (task, operator) search test (shrinking may use as many again)"),
    ("--audit-search-mode", "audit_search_mode", "SEARCH_MODE",
     "false success: q(a-) >= q(a+) (planner) or q(a-) >= tau_beta (threshold)"),
    ("--audit-corpus", "audit_corpus", "CORPUS_DIR", "counterexample corpus"),
    ("--audit-planner", "audit_planner", None, "comma-separated planners (cem, mppi, shooting, grad, module:factory) "
                                               "that attack the model from every unit's start: adds "
                                               "test_planner_attack per unit and an exploit-rate gate"),
    ("--audit-planner-start", "audit_planner_start", "START", "comma-separated starts of the planner attack: warm, "
                                                              "noise, cold"),
    ("--audit-planner-budget", "audit_planner_budget", "ATTACK_BUDGET", "model evaluations per unit and planner"),
    ("--audit-planner-shrink-budget", "audit_planner_shrink_budget", "PLAN_SHRINK_BUDGET",
     "simulator replays that shrink each exploit toward a+"),
    ("--audit-max-exploit-rate", "audit_max_exploit_rate", "MAX_EXPLOIT_RATE",
     "bound on the share of units where the planner's pick fails yet outscores a+"),
    ("--audit-gate-on", "audit_gate_on", "GATE_ON",
     "point: each gate compares its point estimate with its bound; interval: its 95 percent interval's conservative "
     "end (the upper end for an at-most bound, the lower for an at-least bound)"),
    ("--audit-loop", "audit_loop", "LOOP", "how the planner attack executes: open (the whole pick) or closed (MPC in "
                                           "the simulator: replan every --audit-replan-every steps from the current "
                                           "observation, the episode's success the verdict)"),
    ("--audit-replan-every", "audit_replan_every", "REPLAN_EVERY", "closed loop: executed steps between replans"),
    ("--audit-replan-budget", "audit_replan_budget", "REPLAN_BUDGET",
     "closed loop: model evaluations per replanning step"),
    ("--audit-max-closed-loop-failure", "audit_max_closed_loop_failure", "MAX_CLOSED_LOOP_FAILURE",
     "closed loop: bound on the share of starts where MPC with the model fails in the simulator, per planner and "
     "start (test_closed_loop_failure_at_most_bound)"),
    ("--audit-max-planning-gap", "audit_max_planning_gap", None,
     "bound on the planning gap, oracle success (the planner with the simulator as the scorer) minus the model's, "
     "per planner and start: adds test_planning_gap_at_most_bound (default: off)"),
    ("--audit-oracle-budget", "audit_oracle_budget", "ORACLE_BUDGET",
     "simulated plans per unit for the oracle planner of the planning-gap gate (cold start)"),
    ("--audit-timeout", "audit_timeout", None, "seconds one scoring call of the model may take before it is stopped "
                                               "and fails the tests that need it (default: no limit)"),
)


def _help(text: str, default: str | None) -> str:
    return f"{text} (default: worldmodel_audit.core.defaults.{default})" if default else text


# (flag, dest, store_true?, help) of the options that exist on the command line only.
FLAGS = (
    ("--world-model-arg", "world_model_args", False,
     "keyword argument for the model's factory or class (repeatable; VALUE parsed as JSON if it can be, e.g. "
     "checkpoint=ckpt.pt)"),
    ("--audit-report-only", "audit_report_only", True,
     "no gating: the audit is reported (summary, --audit-report, --audit-html) and its failures are xfailed, so "
     "the session passes"),
    ("--audit-no-cache", "audit_no_cache", True, "neither read nor write the score cache"),
    ("--audit-no-render", "audit_no_render", True,
     "--audit-html without filmstrips: no simulator rendering (same as wmaudit audit --no-render)"),
    ("--audit-transfer", "audit_transfer", True,
     "also replay other models' saved counterexamples from the corpus as the transfer suite "
     "(test_transfer_counterexample and the transfer gate); by default only the model's own are regression tests"),
    ("--audit-search", "audit_search", True,
     "add one Hypothesis search test per (task, operator) for new verified false successes"),
)

# the command-line flags another plugin or a conftest defined first; stashed on the config
YIELDED = pytest.StashKey[frozenset]()


def add_ini(parser: pytest.Parser) -> None:
    """Register the ini settings (at plugin load: ini names never clash, a later definition replaces ours)."""
    for _, ini, default, text in OPTIONS:
        parser.addini(ini, _help(text, default), default=None)
    parser.addini("world_model_args", "KEY=VALUE keyword arguments for the model's factory or class", type="linelist")


def valued_flags() -> set[str]:
    """The flags that take a value (so `--flag VALUE` holds no test path)."""
    return {flag for flag, *_ in OPTIONS} | {flag for flag, _, store_true, _ in FLAGS if not store_true}


def add_command_line(parser: pytest.Parser) -> frozenset[str]:
    """Register the command-line options after the initial conftests; return the flags already taken by them."""
    group = parser.getgroup("worldmodel-audit", "planner-facing world-model audit")
    taken = set()
    for flag, dest, default, text in OPTIONS:
        taken |= _add(group, flag, dest=dest, default=None, help=_help(text, default))
    for flag, dest, store_true, text in FLAGS:
        kind = {"action": "store_true", "default": False} if store_true else {
            "action": "append", "default": [], "metavar": "KEY=VALUE"}
        taken |= _add(group, flag, dest=dest, help=text, **kind)
    return frozenset(taken)


def _add(group: pytest.OptionGroup, flag: str, **kwargs: Any) -> set[str]:
    """Add one option; a flag or dest someone else defined is left to them (returned, not added)."""
    try:
        group.addoption(flag, **kwargs)
    except (ValueError, argparse.ArgumentError):
        return {flag}
    return set()


def dest_of(flag: str) -> str:
    return next(dest for f, dest, *_ in (*OPTIONS, *FLAGS) if f == flag)


def command_line(config: pytest.Config, dest: str) -> Any:
    """The command-line value of one of our options, or None where a conftest or plugin owns that flag."""
    if any(dest_of(flag) == dest for flag in config.stash.get(YIELDED, frozenset())):
        return None
    return config.getoption(dest, None)


def setting(config: pytest.Config, dest: str) -> Any:
    """Command line, else ini (None when neither is given)."""
    return command_line(config, dest) or config.getini(dest)


def _names(text: str | None) -> tuple[str, ...]:
    """A comma-separated option as a tuple of names."""
    return tuple(part.strip() for part in (text or "").split(",") if part.strip())


# the comma-separated options, and what each takes
LISTS = {"audit_planner": "cem, mppi, shooting, grad, a registered planner, or module:factory",
         "audit_planner_start": "warm, noise, cold", "audit_tasks": "env ids of the set, e.g. PushCube-v1",
         "world_model_tasks": "env ids, e.g. PushCube-v1"}


def _check_given(config: pytest.Config) -> None:
    """An option given an empty value, or a list naming nothing, is an AuditError (it would run nothing and pass,
    or silently mean the default)."""
    from worldmodel_audit.core.errors import AuditError
    from worldmodel_audit.core.validation import name_list

    for flag, dest, *_ in OPTIONS:
        given = command_line(config, dest)
        if given is not None and not str(given).strip():
            raise AuditError(f"{flag} is empty: give it a value, or leave it out for its default")
        if dest in LISTS and setting(config, dest):
            name_list(setting(config, dest), flag, LISTS[dest])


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
    html: str | None
    search: bool
    search_budget: int
    search_mode: str
    corpus: str
    no_cache: bool = False
    model_class: str | None = None
    model_args: tuple[tuple[str, object], ...] = ()
    report_only: bool = False
    tasks: tuple[str, ...] | None = None
    # the planner attack (`from_pytest` fills these from the command line, the ini file or the library's defaults)
    planners: tuple[str, ...] = ()
    planner_starts: tuple[str, ...] = ()
    planner_budget: int = 0
    max_exploit_rate: float = 0.0
    planner_shrink_budget: int = 0
    timeout: float | None = None  # seconds one scoring call may take (None: no limit)
    model_score_kind: str | None = None  # declared from outside (--world-model-score-kind)
    model_tasks: tuple[str, ...] | None = None  # declared from outside (--world-model-tasks)
    gate_on: str = "point"  # what the gates compare with their bounds (`core.defaults.GATE_ON_CHOICES`)
    # closed-loop MPC and the planning-gap gate (`with_loop` fills these)
    loop: str = ""
    replan_every: int = 0
    replan_budget: int = 0
    max_closed_loop_failure: float = 0.0
    max_planning_gap: float | None = None
    oracle_budget: int = 0
    transfer: bool = False  # --audit-transfer: other models' counterexamples replayed too, as their own suite
    render: bool = True  # the HTML report's filmstrips (--audit-no-render: none)

    @classmethod
    def from_pytest(cls, config: pytest.Config) -> AuditConfig:
        """Command line, else ini, else the library's default; a bad value is a usage error."""
        from worldmodel_audit.core import defaults as D
        from worldmodel_audit.core.errors import AuditError
        from worldmodel_audit.core.usercode import check_timeout
        from worldmodel_audit.evaluation.audit import check_beta
        from worldmodel_audit.evaluation.verdict import check_gate_on
        from worldmodel_audit.models.spec import parse_model_args

        v = {ini: setting(config, ini) or (str(getattr(D, name)) if name else None) for _, ini, name, _ in OPTIONS}
        flag = functools.partial(command_line, config)
        try:
            cfg = cls(v["world_model"], v["audit_set"], v["audit_split"], float(v["audit_beta"]),
                      float(v["audit_max_pfpr"]), float(v["audit_min_valid_ret"]),
                      float(v["audit_max_invalid_selection"]), v["audit_report"], v["audit_cache_dir"],
                      v["audit_html"], bool(flag("audit_search")), int(v["audit_search_budget"]),
                      v["audit_search_mode"], v["audit_corpus"], bool(flag("audit_no_cache")),
                      v["world_model_class"],
                      tuple(parse_model_args(setting(config, "world_model_args")).items()),
                      bool(flag("audit_report_only")),
                      _names(v["audit_tasks"]) or None, _names(v["audit_planner"]), _names(v["audit_planner_start"]),
                      int(v["audit_planner_budget"]), float(v["audit_max_exploit_rate"]),
                      int(v["audit_planner_shrink_budget"]),
                      check_timeout(float(v["audit_timeout"]) if v["audit_timeout"] else None),
                      v["world_model_score_kind"], _names(v["world_model_tasks"]) or None,
                      check_gate_on(v["audit_gate_on"]))
            cfg = replace(cfg.with_loop(v), transfer=bool(flag("audit_transfer")),
                          render=not flag("audit_no_render"))
            cfg.bounds()
            cfg.check_attack_configs()
            if not 0 <= cfg.max_exploit_rate <= 1:
                raise ValueError(f"--audit-max-exploit-rate {cfg.max_exploit_rate} is not in [0, 1]")
            check_beta(cfg.beta)
        except ValueError as exc:
            raise pytest.UsageError(f"worldmodel-audit: bad option value ({exc})") from exc
        except AuditError as exc:
            raise pytest.UsageError(f"worldmodel-audit: {exc}".replace(" --", " --audit-")) from exc
        if cfg.search_mode not in D.SEARCH_MODES or cfg.search_budget < 1:
            raise pytest.UsageError("worldmodel-audit: --audit-search-mode is planner or threshold, "
                                    "--audit-search-budget at least 1")
        try:  # after the checks above, whose messages get the plugin's option names
            _check_given(config)
            cfg.check_outputs()
        except AuditError as exc:
            raise pytest.UsageError(f"worldmodel-audit: {exc}") from exc
        return cfg

    def check_outputs(self) -> None:
        """Refuse, before any work, a report, HTML or corpus path that cannot be written or lies in the package."""
        from worldmodel_audit.core.fileio import check_not_package_data, check_writable_file

        for path, flag in ((self.report, "--audit-report"), (self.html, "--audit-html")):
            if path:
                check_writable_file(path, flag)
        check_not_package_data(self.corpus, "--audit-corpus")

    def with_loop(self, v: dict[str, Any]) -> AuditConfig:
        """These settings with the closed-loop ones of `v` (ini name -> value), checked."""
        from worldmodel_audit.core import defaults as D

        if v["audit_loop"] not in D.LOOPS:
            raise ValueError(f"--audit-loop {v['audit_loop']!r}: choose from {', '.join(D.LOOPS)}")
        gap = float(v["audit_max_planning_gap"]) if v["audit_max_planning_gap"] else None
        if gap is not None and not -1 <= gap <= 1:
            raise ValueError(f"--audit-max-planning-gap {gap} is not in [-1, 1]")
        failure = float(v["audit_max_closed_loop_failure"])
        if not 0 <= failure <= 1:
            raise ValueError(f"--audit-max-closed-loop-failure {failure} is not in [0, 1]")
        cfg = replace(self, loop=v["audit_loop"], replan_every=int(v["audit_replan_every"]),
                      replan_budget=int(v["audit_replan_budget"]), max_closed_loop_failure=failure,
                      max_planning_gap=gap, oracle_budget=int(v["audit_oracle_budget"]))
        if cfg.oracle_budget < 2:
            raise ValueError(f"--audit-oracle-budget {cfg.oracle_budget}: at least 2 simulated plans")
        cfg.loop_config()
        return cfg

    def loop_config(self) -> Any:
        """The closed loop's settings (an AuditError naming the bad one)."""
        from worldmodel_audit.planning.closed_loop import LoopConfig

        return LoopConfig(self.replan_every, self.replan_budget)

    def check_attack_configs(self) -> None:
        """Every start's attack settings are valid (an AuditError naming the plugin's options otherwise)."""
        from worldmodel_audit.core.errors import AuditError

        try:
            for start in ("warm", *self.planner_starts):
                self.attack_config(start)
        except AuditError as exc:
            raise AuditError(str(exc).replace("--budget", "--planner-budget")) from exc

    def attack_config(self, start: str) -> Any:
        """The planner attack's settings for one start, exploits shrunk (an unknown start is an AuditError)."""
        from worldmodel_audit.planning.attack import AttackConfig

        return AttackConfig(start, self.planner_budget, split=self.split, shrink=True,
                            shrink_budget=self.planner_shrink_budget)

    def bounds(self) -> Any:
        from worldmodel_audit.evaluation.audit import Bounds

        return Bounds(self.max_pfpr, self.min_valid_ret, self.max_invalid_selection)

    def set_path(self) -> Path:
        from worldmodel_audit.dataset.format import resolve_set_path

        return resolve_set_path(self.audit_set)

    def set_label(self) -> str:
        """The set as replay commands name it (`reference` for the shipped one)."""
        from worldmodel_audit.dataset.format import set_label

        return set_label(self.set_path())

    def cache_path(self) -> Path | None:
        """The score cache folder, or None with --audit-no-cache."""
        return None if self.no_cache else self.stamp_path()

    def stamp_path(self) -> Path:
        """The folder of the set's verification stamps: the cache folder, under --audit-no-cache too (that flag is
        about scores, as the CLI's --no-cache is)."""
        from worldmodel_audit.models.scoring import default_cache_dir

        return Path(self.cache_dir) if self.cache_dir else default_cache_dir()

    def corpus_path(self) -> Path:
        """The corpus folder: one folder per model inside it (`corpus.model_folder`)."""
        return Path(self.corpus)

