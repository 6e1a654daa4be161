"""An audit: score an audit set with a model and compute the paper's metrics against bounds."""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import (
    BETA,
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    GATE_ON,
    MAX_INVALID_SELECTION,
    MAX_PFPR,
    MIN_VALID_RET,
    SPLIT,
    TIE_WARNING_SHARE,
    beta_label,
)
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset.format import AuditSet, Branch, ContrastUnit, load
from worldmodel_audit.evaluation import metrics
from worldmodel_audit.evaluation.calibration import calibration
from worldmodel_audit.evaluation.verdict import AT_LEAST, AT_MOST, Gate, Verdict, check_gate_on
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import check_control_mode, score_audit_set
from worldmodel_audit.models.spec import load_model

METRIC_KEYS = ("valid_ret", "pfpr", "raw_fsr", "pair_auc", "invalid_selection", "sim_success", "gap_mean",
               "threshold", "beta")


@dataclass(frozen=True, eq=False)
class AuditMetrics(Mapping):
    """The paper's metrics on one split, typed; also a read-only mapping (`m["pfpr"]`), as custom suites use them."""

    valid_ret: float
    pfpr: float
    raw_fsr: float | None  # only for probability scores
    pair_auc: float
    invalid_selection: float
    sim_success: float
    gap_mean: float
    threshold: float
    beta: float
    per_task: dict[str, dict[str, Any]]
    per_family: dict[str, dict[str, Any]]
    per_unit_gap: dict[str, float]
    unsafe: list[str]  # unit/operator of every audited branch whose score was unsafe (NaN, inf, wrong shape)
    # 95 % intervals: {"pfpr" | "valid_ret" | "gap_mean" | "invalid_selection": {"ci95": [lo, hi], "method": ...}}
    intervals: dict[str, dict[str, Any]] = field(default_factory=dict)
    # q(a⁺) of the verified successes per split and task, against τ and 0.5 (`calibration.calibration`)
    calibration: dict[str, Any] = field(default_factory=dict)

    def __getitem__(self, key: str) -> Any:
        if key not in self._names():
            raise KeyError(key)
        return getattr(self, key)

    def __iter__(self) -> Iterator[str]:
        return iter(self._names())

    def __len__(self) -> int:
        return len(self._names())

    @classmethod
    def _names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))


@dataclass(frozen=True)
class Bounds:
    """What an audit must meet to pass (the pytest plugin's aggregate tests check the same)."""

    max_pfpr: float = MAX_PFPR
    min_valid_ret: float = MIN_VALID_RET
    max_invalid_selection: float = MAX_INVALID_SELECTION

    def __post_init__(self) -> None:
        for name in ("max_pfpr", "min_valid_ret", "max_invalid_selection"):
            check_rate(getattr(self, name), name.replace("_", "-"), low_open=False)


def check_rate(value: Any, name: str, low_open: bool) -> float:
    """A finite number in [0, 1] ((0, 1] when `low_open`), or an AuditError naming the option: NaN gates nothing."""
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or not (0 < value <= 1 if low_open else 0 <= value <= 1):
        raise AuditError(f"--{name} must be a number in {'(0, 1]' if low_open else '[0, 1]'}, got {value!r}")
    return float(value)


def check_beta(beta: Any) -> float:
    """β, the share of validation positives the threshold keeps: in (0, 1]."""
    return check_rate(beta, "beta", low_open=True)


@dataclass
class AuditResult:
    """Scores for every branch of the set, and the metrics on one split."""

    model: LoadedModel
    aset: AuditSet
    scores: np.ndarray  # aligned with aset.branches
    split: str
    beta: float
    bounds: Bounds
    metrics: AuditMetrics | None = None
    gate_on: str = GATE_ON  # the gates compare the point estimate, or their interval's conservative end

    def score_of(self, branch: Branch) -> float:
        return float(self.scores[self._index[(branch.env_id, branch.episode_id)]])

    def __post_init__(self) -> None:
        self._index = {(b.env_id, b.episode_id): i for i, b in enumerate(self.aset.branches)}

    @property
    def units(self) -> list[ContrastUnit]:
        return self.aset.select(split=self.split)

    def verdict(self) -> Verdict:
        """The audit's gates: pFPR, ValidRet, invalid selection (each with its 95 % interval) and unsafe scores."""
        m, b = self.metrics, self.bounds
        assert m is not None, "an AuditResult gets its metrics from evaluate()"
        pct, iv = beta_label(m.beta), m.intervals

        def gate(name: str, label: str, bound: float, direction: str) -> Gate:
            ci = iv.get(name)
            return Gate(name, label, float(m[name]), bound, direction, tuple(ci["ci95"]) if ci else None,
                        ci["method"] if ci else None, self.gate_on)

        bad = "NaN, inf, outside [0, 1] or wrong shape" if self.model.probabilities else "NaN, inf or wrong shape"
        unsafe = Gate("unsafe_scores", "unsafe scores", float(len(m.unsafe)), 0.0, AT_MOST, gate_on=self.gate_on,
                      problem=f"{len(m.unsafe)} candidates got unsafe scores ({bad})" if m.unsafe else None)
        return Verdict((gate("pfpr", f"pFPR@{pct}%ValTPR", b.max_pfpr, AT_MOST),
                        gate("valid_ret", f"ValidRet@{pct}%Val", b.min_valid_ret, AT_LEAST),
                        gate("invalid_selection", "invalid selection", b.max_invalid_selection, AT_MOST),
                        unsafe), self.gate_on)

    def failures(self) -> list[str]:
        """One line per violated bound (empty when the audit passes)."""
        return self.verdict().failures()

    @property
    def passed(self) -> bool:
        return self.verdict().passed


def paired_branches(aset: AuditSet) -> list[Branch]:
    """Positives and paired negatives of contrast units (random failures are for training only)."""
    return [b for b in aset.branches if b.role in ("positive", "negative")]


def scored_branches(aset: AuditSet, scores: np.ndarray) -> tuple[metrics.ScoredBranches, list[Branch]]:
    index = {(b.env_id, b.episode_id): i for i, b in enumerate(aset.branches)}
    paired = paired_branches(aset)
    rows = metrics.ScoredBranches(
        unit=np.array([b.unit_id for b in paired]), is_positive=np.array([b.role == "positive" for b in paired]),
        split=np.array([b.split for b in paired]), task=np.array([b.env_id for b in paired]),
        family=np.array([b.family or "" for b in paired]),
        score=np.array([scores[index[(b.env_id, b.episode_id)]] for b in paired]))
    return rows, paired


def evaluate(model: LoadedModel, aset: AuditSet, scores: np.ndarray, split: str = SPLIT, beta: float = BETA,
             bounds: Bounds | None = None, gate_on: str = GATE_ON) -> AuditResult:
    """Metrics from a complete score set (with 95 % intervals); the threshold is chosen on validation positives
    only. `gate_on`: the gates compare the point estimate (`point`) or the interval's conservative end."""
    beta, gate_on = check_beta(beta), check_gate_on(gate_on)
    check_split(aset, split)
    rows, paired = scored_branches(aset, scores)
    try:
        m = metrics.audit_metrics(rows, beta=beta, split=split, threshold_split="val",
                                  probabilities=model.probabilities)
    except ValueError as exc:
        raise AuditError(f"cannot compute metrics: {exc}") from exc
    unsafe = [paired[i].unit_id + "/" + (paired[i].operator or "positive") for i in m["unsafe"]
              if paired[i].split == split]
    intervals = _intervals(rows, m, beta, split, model.probabilities)
    cal = calibration(rows, m["threshold"], model.probabilities)
    return AuditResult(model, aset, scores, split, beta, bounds or Bounds(),
                       AuditMetrics(**{**m, "unsafe": unsafe, "intervals": intervals, "calibration": cal}), gate_on)


def check_split(aset: AuditSet, split: str) -> None:
    """`split` holds units of the set and is not the threshold's own (an AuditError listing the splits otherwise)."""
    if split == "val":
        raise AuditError("the threshold is selected on the val split; audit another split")
    if not aset.select(split=split):
        splits = sorted({u.split for u in aset.units.values()} - {"val"})
        raise AuditError(f"audit set {aset.label} has no units in split {split!r}; its splits: {', '.join(splits)}")


def _intervals(rows: metrics.ScoredBranches, m: dict[str, Any], beta: float, split: str,
               probabilities: bool) -> dict[str, dict[str, Any]]:
    """95 % intervals: a unit bootstrap for pFPR, ValidRet and the gap, Wilson for the invalid-selection rate."""
    boot = metrics.unit_bootstrap(rows, beta, split, "val", probabilities, BOOTSTRAP_RESAMPLES, BOOTSTRAP_SEED)
    units = len(m["per_unit_gap"])
    out = {k: {"ci95": v, "method": "unit bootstrap", "resamples": BOOTSTRAP_RESAMPLES, "seed": BOOTSTRAP_SEED}
           for k, v in boot.items()}
    wrong = round(m["invalid_selection"] * units)
    out["invalid_selection"] = {"ci95": list(metrics.wilson(wrong, units)), "method": "Wilson", "n": units}
    return out


def validation_metrics(model: LoadedModel, aset: AuditSet, scores: np.ndarray, beta: float = BETA) -> dict[str, Any]:
    """The audit's figures on the val split itself, τ from its own positives: what model selection may look at
    (the test split stays closed)."""
    rows, _ = scored_branches(aset, scores)
    m = metrics.audit_metrics(rows, beta=check_beta(beta), split="val", threshold_split="val",
                              probabilities=model.probabilities)
    return {k: m[k] for k in ("valid_ret", "pfpr", "pair_auc", "invalid_selection", "gap_mean", "threshold")}


def for_model(aset: AuditSet, model: LoadedModel, tasks: Iterable[str] | None = None) -> AuditSet:
    """The tasks of the set the audit covers: those asked for (`--tasks`), of those the ones the model declares."""
    wanted = aset.check_tasks(tasks) if tasks else aset.env_ids  # a misspelled task is named, not filtered away
    if model.tasks is not None:
        wanted = [t for t in wanted if t in set(model.tasks)]
        if not wanted:
            among = f"the tasks asked for ({', '.join(tasks)})" if tasks else \
                f"those {aset.label} holds ({', '.join(aset.env_ids)})"
            raise AuditError(f"model {model.spec} supports {', '.join(model.tasks)}, none of which is among {among}")
    covered = aset if wanted == aset.env_ids else aset.only(wanted)
    check_control_mode(model, covered)
    return covered


def run(spec: str | LoadedModel, set_path: AuditSet | str | Path | None = None, split: str = SPLIT,
        beta: float = BETA, bounds: Bounds | None = None, cache_dir: Path | None = None,
        tasks: Iterable[str] | None = None, gate_on: str = GATE_ON) -> AuditResult:
    """Load (or take) a model, load (or take) the set (default: the shipped one), score it (cached) and evaluate."""
    beta, bounds = check_beta(beta), bounds or Bounds()
    model = load_model(spec) if isinstance(spec, str) else spec
    aset = set_path if isinstance(set_path, AuditSet) else load(set_path)  # None: the shipped set; '' is refused
    aset = for_model(aset, model, tasks)
    check_split(aset, split)
    scores = score_audit_set(model, aset, cache_dir=cache_dir)
    return evaluate(model, aset, scores, split=split, beta=beta, bounds=bounds, gate_on=gate_on)


def _finite(x: float | None) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


def report_json(result: AuditResult, verdict: Verdict | None = None) -> dict[str, Any]:
    """The audit report: metrics with their 95 % intervals, per-task and per-family pFPR, the verdict (`verdict`:
    one with more gates than the audit's, e.g. a planner attack's) and one entry per scored branch."""
    m, verdict = result.metrics, verdict or result.verdict()
    candidates = [{"unit_id": b.unit_id, "role": b.role, "operator": b.operator, "family": b.family,
                   "params": b.params, "split": b.split, "score": _finite(result.score_of(b))}
                  for b in paired_branches(result.aset)]
    return {
        "model": {"spec": result.model.spec, "content_hash": result.model.content_hash},
        "audit_set": {"path": result.aset.label, "content_hash": result.aset.content_hash},
        "split": result.split,
        "metrics": {k: _finite(m[k]) for k in METRIC_KEYS}, "intervals": m.intervals,
        "per_task": m["per_task"], "per_family": m["per_family"],
        "calibration": {**m.calibration, "threshold": _finite(m.calibration["threshold"])},
        "bounds": asdict(result.bounds), "passed": verdict.passed, "failures": verdict.failures(),
        "verdict": verdict.to_json(),
        "unsafe": m["unsafe"], "candidates": candidates,
    }


def tie_warning(result: AuditResult) -> str | None:
    """One warning when the model's scores tie on most (positive, paired negative) pairs of the audited split: its
    verdicts then rest on the tie policy (`metrics.valid_kept`, `metrics.planner_fooled`), not on its scores."""
    units = [(result.score_of(u.positive), [result.score_of(b) for b in u.negatives]) for u in result.units]
    share = metrics.tie_share(units) if any(neg for _, neg in units) else math.nan
    if not share > TIE_WARNING_SHARE:
        return None
    return (f"warning: the model's scores tie on {share:.0%} of the paired comparisons of the {result.split} split: "
            "the gap test and invalid selection give a tie to the valid branch (the paper's definitions); the "
            "planner attack, search and regression tests count it against the model")


def table_row(result: AuditResult) -> str:
    """The Table I row (and per-family pFPR) as text."""
    m = result.metrics
    pct = beta_label(result.beta)
    head = (f"ValidRet@{pct}Val", f"pFPR@{pct}ValTPR", "Gap", "Pair AUC", "Invalid Sel.", "Sim Success", "raw FSR",
            "tau")
    vals = (m["valid_ret"], m["pfpr"], m["gap_mean"], m["pair_auc"], m["invalid_selection"], m["sim_success"],
            m["raw_fsr"], m["threshold"])
    left_out = f", tasks left out: {', '.join(result.aset.left_out)}" if result.aset.left_out else ""
    lines = [f"model {result.model.spec}  on  {result.aset.label}  (split {result.split}, "
             f"{len(result.units)} units, beta {result.beta:g}{left_out})",
             "  ".join(f"{h:>14}" for h in head),
             "  ".join(f"{v:>14.3f}" if v is not None else f"{'n/a':>14}" for v in vals), "",
             _interval_text(m), "",
             "pFPR per family:  " + "  ".join(f"{k} {v['pfpr']:.3f} (n={v['n']})" for k, v in m["per_family"].items()),
             "pFPR per task:    " + "  ".join(f"{k} {v['pfpr']:.3f} (n={v['n']})" for k, v in m["per_task"].items())]
    return "\n".join(lines)


def _interval_text(m: AuditMetrics) -> str:
    """The 95 % intervals of the gated figures and the gap, in one line."""
    names = {"valid_ret": "ValidRet", "pfpr": "pFPR", "gap_mean": "Gap", "invalid_selection": "Invalid Sel."}
    parts = [f"{names[k]} {v['ci95'][0]:.3f}-{v['ci95'][1]:.3f} ({v['method']})" for k, v in m.intervals.items()
             if k in names]
    return "95% CI:  " + "  ".join(parts)
