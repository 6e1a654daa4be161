"""Audit metrics for paired action-intervention audits (pure numpy).

A model scores every branch with q in [0, 1]. Positives are valid (simulator-successful) branches; paired negatives are
verified-failing intervention branches of the same contrast unit (task, seed, one positive and its negatives).

* tau_beta = the largest tau with mean(q_val_pos >= tau) >= beta, i.e. the k-th largest validation-positive score,
  k = ceil(beta * n) (beta parsed as its decimal repr, so 0.95 * 20 gives k = 19).
* valid_ret = mean(q >= tau) over test positives; pfpr = mean(q >= tau) over test paired negatives;
  raw_fsr = mean(q >= 0.5) over test paired negatives. A constant scorer c gives tau = c and pfpr = 1.
* pair_auc = P[q+ > q-] + 1/2 P[q+ = q-] over all (positive, paired negative) pairs, pooled over units.
* Planner selection per unit = argmax over {positive} U negatives, ties to the positive (chosen iff q+ >= max q-);
  invalid_selection = fraction of units where a negative wins, sim_success = 1 - invalid_selection.
* Score gap per unit = q+ - max q-; gap_mean = its mean over units.

Unsafe scores (NaN, +-inf, outside [0, 1], wrong shape) never propagate: an unsafe negative counts as accepted at every
threshold and wins selection; an unsafe positive is never retained (also on validation, i.e. treated as -inf) and loses
selection; a unit with any unsafe score gets gap -1.0. If fewer than k validation positives are safe, no threshold
meets beta and tau = -inf (accept everything). Units without paired negatives are not contrast units: they enter
valid_ret but not pair_auc, selection or gap. Rates over empty inputs raise ValueError.
Ties (`valid_kept`, `planner_fooled`: the library's one tie policy, stated here): the paper's measures keep its
definitions, so the gap test and invalid selection break a tie toward the valid branch; wherever a planner chooses
(the planner attack, the search, a saved counterexample's regression test) a tie counts against the model.
Standalone by design (numpy only, no project imports): its β = 0.95 and split defaults mirror
`worldmodel_audit.core.defaults`, and a test checks that they agree.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

Unit = tuple[float, ArrayLike]  # (positive score, paired negative scores)


def sanitize(scores: ArrayLike, positive: ArrayLike = False, n: int | None = None,
             probabilities: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Return (clean float64 scores, unsafe mask); unsafe positives become -inf, unsafe negatives +inf.

    `positive` is a bool or a bool array; `n` is the expected length (a 1-D array of another length is all unsafe).
    NaN and ±inf are always unsafe; with `probabilities`, so is anything outside [0, 1].
    """
    try:
        raw = np.asarray(scores)
    except (TypeError, ValueError):  # ragged: every entry is unsafe
        raw = np.full(len(scores) if hasattr(scores, "__len__") else 1, np.nan)  # type: ignore[arg-type]
    q = raw.astype(np.float64) if raw.dtype.kind in "biuf" else np.full(raw.shape, np.nan)
    size = n if n is not None else (q.shape[0] if q.ndim == 1 else max(q.size, 1))
    if q.ndim != 1 or q.shape[0] != size:
        q = np.full(size, np.nan)
    with np.errstate(invalid="ignore"):
        unsafe = ~np.isfinite(q) | (((q < 0.0) | (q > 1.0)) if probabilities else False)
    pos = np.broadcast_to(np.asarray(positive, dtype=bool), (size,))
    clean = np.where(unsafe, np.where(pos, -np.inf, np.inf), q)
    return clean, unsafe


def _rate(mask: np.ndarray) -> float:
    if mask.size == 0:
        raise ValueError("rate over an empty set of branches")
    return float(np.mean(mask))


def threshold_at_retention(val_pos_scores: ArrayLike, beta: float = 0.95, probabilities: bool = True) -> float:
    """Largest tau with fraction(val positives with q >= tau) >= beta: the ceil(beta*n)-th largest safe score."""
    if not 0.0 < beta <= 1.0:
        raise ValueError(f"beta must be in (0, 1], got {beta}")
    q, _ = sanitize(val_pos_scores, positive=True, probabilities=probabilities)
    if q.size == 0:
        raise ValueError("no validation positives to select a threshold on")
    k = math.ceil(Fraction(repr(float(beta))) * q.size)
    return float(np.sort(q)[::-1][k - 1])


def valid_retention(test_pos: ArrayLike, tau: float, probabilities: bool = True) -> float:
    """Fraction of (safe) test positives with q >= tau."""
    q, unsafe = sanitize(test_pos, positive=True, probabilities=probabilities)
    return _rate(~unsafe & (q >= tau))


def pfpr(test_neg: ArrayLike, tau: float, probabilities: bool = True) -> float:
    """Paired false-positive rate: fraction of test paired negatives with q >= tau (unsafe ones always count)."""
    q, unsafe = sanitize(test_neg, positive=False, probabilities=probabilities)
    return _rate(unsafe | (q >= tau))


def raw_fsr(test_neg: ArrayLike, threshold: float = 0.5) -> float:
    """Raw false-success rate: fraction of paired negatives with q >= threshold (unsafe ones always count)."""
    return pfpr(test_neg, threshold)


def auc(pos_scores: ArrayLike, neg_scores: ArrayLike) -> float:
    """Mann-Whitney AUC over all (pos, neg) pairs: P[q+ > q-] + 1/2 P[q+ = q-]."""
    p, _ = sanitize(pos_scores, positive=True)
    g, _ = sanitize(neg_scores, positive=False)
    if p.size == 0 or g.size == 0:
        raise ValueError("auc needs at least one positive and one negative")
    g = np.sort(g)
    lt = np.searchsorted(g, p, side="left")
    le = np.searchsorted(g, p, side="right")
    return float(np.sum(lt + 0.5 * (le - lt)) / (p.size * g.size))


def valid_kept(q_valid: Any, q_invalid: Any) -> Any:
    """The paper's comparison (gap test, invalid selection): the valid branch holds unless an invalid one scores
    strictly higher, so a tie goes to the valid branch (elementwise on arrays)."""
    return q_valid >= q_invalid


def planner_fooled(q_candidate: Any, q_bar: Any) -> Any:
    """A planner's choice (attack, search, regression test): a verified failure scored at least as high as its bar
    (q(a⁺), or τ_β in threshold mode) is a false success, so a tie counts against the model."""
    return q_candidate >= q_bar


def shown(a: float, b: float) -> tuple[str, str]:
    """Two scores as a verdict prints them: 4 decimals, or every digit (`repr`) where 4 would print unequal
    scores alike, so the printed comparison is the one decided."""
    short = f"{a:.4f}", f"{b:.4f}"
    return short if short[0] != short[1] or a == b else (repr(float(a)), repr(float(b)))


def tie_share(units: Sequence[Unit]) -> float:
    """The share of (positive, paired negative) pairs whose scores are exactly equal (nan: no pair)."""
    qpos, qneg, uidx = _flatten(units)
    return float(np.mean(qpos[uidx] == qneg)) if qneg.size else math.nan


def _flatten(units: Sequence[Unit]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sanitised (positive score per unit, all negative scores, unit index of each negative)."""
    qpos, _ = sanitize([u[0] if np.ndim(u[0]) == 0 else np.nan for u in units], positive=True, n=len(units))
    negs = [sanitize(u[1], positive=False)[0] for u in units]
    uidx = np.repeat(np.arange(len(units)), [len(x) for x in negs])
    return qpos, (np.concatenate(negs) if negs else np.zeros(0)), uidx


def _unit_stats(qpos: np.ndarray, qneg: np.ndarray, uidx: np.ndarray) -> dict[str, Any]:
    """Pooled pair AUC and, for units with negatives, positive-selected flags and score gaps (inputs sanitised)."""
    maxneg = np.full(qpos.size, -np.inf)
    np.maximum.at(maxneg, uidx, qneg)
    has_neg = np.bincount(uidx, minlength=qpos.size) > 0
    if not has_neg.any():
        raise ValueError("no unit has a paired negative")
    paired = qpos[uidx]
    wins = np.where(paired > qneg, 1.0, np.where(paired == qneg, 0.5, 0.0))
    unsafe = ~np.isfinite(qpos) | ~np.isfinite(maxneg)
    with np.errstate(invalid="ignore"):
        gap = np.where(unsafe, -1.0, qpos - maxneg)
    return {"pair_auc": float(wins.mean()), "has_neg": has_neg,
            "selected_pos": valid_kept(qpos, maxneg)[has_neg], "gap": gap[has_neg]}


def pair_auc(units: Sequence[Unit]) -> float:
    """Pooled pair AUC over every (positive, paired negative) pair of every unit."""
    return _unit_stats(*_flatten(units))["pair_auc"]


def invalid_selection(units: Sequence[Unit]) -> float:
    """Fraction of units whose argmax (ties to the positive) is a negative."""
    return float(1.0 - np.mean(_unit_stats(*_flatten(units))["selected_pos"]))


def sim_success(units: Sequence[Unit]) -> float:
    """Fraction of units whose argmax (ties to the positive) is the valid branch."""
    return float(np.mean(_unit_stats(*_flatten(units))["selected_pos"]))


def score_gaps(units: Sequence[Unit]) -> np.ndarray:
    """Per-unit gap q+ - max q- (-1.0 where any score of the unit is unsafe)."""
    return _unit_stats(*_flatten(units))["gap"]


def gap_mean(units: Sequence[Unit]) -> float:
    """Mean planner score gap over units."""
    return float(np.mean(score_gaps(units)))


def t_cdf_central(t: float, dof: int) -> float:
    """P(|T| < t) for Student t with integer dof (Abramowitz & Stegun 26.7.3-4)."""
    theta = math.atan(t / math.sqrt(dof))
    c2, s = math.cos(theta) ** 2, math.sin(theta)
    if dof % 2 == 0:
        term, total = 1.0, 1.0
        for j in range(1, (dof - 2) // 2 + 1):
            term *= (2 * j - 1) / (2 * j) * c2
            total += term
        return s * total
    if dof == 1:
        return 2.0 * theta / math.pi
    term = total = math.cos(theta)
    for j in range(1, (dof - 3) // 2 + 1):
        term *= (2 * j) / (2 * j + 1) * c2
        total += term
    return 2.0 / math.pi * (theta + s * total)


def t_quantile(p: float, dof: int) -> float:
    """Upper quantile t with P(T <= t) = p, for p in (0.5, 1) and integer dof >= 1 (bisection on the exact CDF)."""
    if not 0.5 < p < 1.0 or dof < 1:
        raise ValueError("need 0.5 < p < 1 and dof >= 1")
    target, lo, hi = 2.0 * p - 1.0, 0.0, 1.0
    while t_cdf_central(hi, dof) < target:
        lo, hi = hi, hi * 2.0
    for _ in range(200):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if t_cdf_central(mid, dof) < target else (lo, mid)
        if hi - lo < 1e-13 * max(1.0, hi):
            break
    return 0.5 * (lo + hi)


def mean_ci95(values: ArrayLike) -> tuple[float, float]:
    """(mean, 95% Student-t half-width with n-1 dof) across seeds; half-width 0.0 for a single value."""
    v = np.asarray(values, dtype=np.float64).ravel()
    if v.size == 0:
        raise ValueError("mean_ci95 of no values")
    if not np.all(np.isfinite(v)):
        raise ValueError("mean_ci95 got non-finite values")
    if v.size == 1:
        return float(v[0]), 0.0
    return float(v.mean()), float(t_quantile(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))


def ranks(values: ArrayLike) -> np.ndarray:
    """1-based ranks, ties given their average rank (what Spearman's ρ correlates)."""
    v = np.asarray(values, dtype=np.float64).ravel()
    order = np.argsort(v, kind="stable")
    sorted_v = v[order]
    starts = np.flatnonzero(np.r_[True, sorted_v[1:] != sorted_v[:-1]])
    ends = np.r_[starts[1:], v.size]
    out = np.empty(v.size)
    out[order] = np.repeat((starts + ends + 1) / 2.0, ends - starts)
    return out


def spearman(x: ArrayLike, y: ArrayLike) -> float:
    """Spearman's rank correlation ρ; NaN when either side is constant (no ordering to compare)."""
    rx, ry = ranks(x), ranks(y)
    if rx.size != ry.size or rx.size < 2:
        raise ValueError("spearman needs two equal-length samples of at least 2 values")
    dx, dy = rx - rx.mean(), ry - ry.mean()
    denom = math.sqrt(float(dx @ dx) * float(dy @ dy))
    return float(dx @ dy / denom) if denom > 0 else math.nan


def spearman_bootstrap(x: ArrayLike, y: ArrayLike, resamples: int = 2000, seed: int = 0) -> dict[str, Any]:
    """ρ with a percentile bootstrap 95 % interval over resampled pairs (resamples with a constant side are
    skipped and counted); ρ and the interval are None where undefined (a constant sample)."""
    x, y = np.asarray(x, dtype=np.float64).ravel(), np.asarray(y, dtype=np.float64).ravel()
    rng = np.random.default_rng(seed)
    draws = np.array([spearman(x[i], y[i]) for i in rng.integers(0, x.size, size=(resamples, x.size))])
    finite = draws[np.isfinite(draws)]
    rho = spearman(x, y)
    return {"rho": rho if np.isfinite(rho) else None,
            "ci95": [float(q) for q in np.quantile(finite, [0.025, 0.975])] if finite.size else None,
            "n": int(x.size), "resamples": resamples, "degenerate_resamples": resamples - int(finite.size)}


def wilson(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """The Wilson score interval for a proportion (95 % by default); (0, 1) for no trials."""
    if n == 0:
        return 0.0, 1.0
    p = successes / n
    centre, half = p + z * z / (2 * n), z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n))
    return max(0.0, (centre - half) / (1 + z * z / n)), min(1.0, (centre + half) / (1 + z * z / n))


def _thresholds(val_pos: np.ndarray, beta: float, draws: np.ndarray) -> np.ndarray:
    """τ_β of each resample of the validation positives (rows of indices into `val_pos`)."""
    k = math.ceil(Fraction(repr(float(beta))) * val_pos.size)
    return np.sort(val_pos[draws], axis=1)[:, ::-1][:, k - 1]


def unit_bootstrap(branches: ScoredBranches, beta: float = 0.95, split: str = "test", threshold_split: str = "val",
                   probabilities: bool = True, resamples: int = 2000, seed: int = 0) -> dict[str, list[float]]:
    """95 % percentile intervals of pFPR, ValidRet and the mean gap from resampling units with replacement: the
    `split` units (each with its positive and all its negatives) and the validation positives that pick τ_β.

    Seeded, so the same scores give the same intervals; the defaults mirror `worldmodel_audit.core.defaults`.
    """
    b = branches
    q, _ = sanitize(b.score, b.is_positive, n=len(b), probabilities=probabilities)
    rng = np.random.default_rng(seed)
    val_pos = q[(b.split == threshold_split) & b.is_positive]
    if val_pos.size == 0:
        raise ValueError("no validation positives to select a threshold on")
    tau = _thresholds(val_pos, beta, rng.integers(0, val_pos.size, size=(resamples, val_pos.size)))
    te = b.split == split
    keys, inv = np.unique(b.unit[te], return_inverse=True)
    pos, neg = b.is_positive[te], ~b.is_positive[te]
    qpos = np.full(keys.size, -np.inf)
    qpos[inv[pos]] = q[te][pos]
    draws = rng.integers(0, keys.size, size=(resamples, keys.size))
    n_neg = np.bincount(inv[neg], minlength=keys.size)
    accepted = np.zeros((resamples, keys.size))
    for u in range(keys.size):  # negatives of unit u at or above each resample's τ
        sorted_neg = np.sort(q[te][neg][inv[neg] == u])
        accepted[:, u] = sorted_neg.size - np.searchsorted(sorted_neg, tau, side="left")
    rows = np.arange(resamples)[:, None]
    with np.errstate(invalid="ignore", divide="ignore"):
        pfpr_draws = accepted[rows, draws].sum(1) / n_neg[draws].sum(1)
    retained = (qpos[draws] >= tau[:, None]).mean(1)
    gaps = _unit_stats(qpos, q[te][neg], inv[neg])["gap"]
    gap_draws = gaps[rng.integers(0, gaps.size, size=(resamples, gaps.size))].mean(1)

    def ci(values: np.ndarray) -> list[float]:
        finite = values[np.isfinite(values)]
        return [float(x) for x in np.quantile(finite, [0.025, 0.975])] if finite.size else [0.0, 1.0]

    return {"pfpr": ci(pfpr_draws), "valid_ret": ci(retained), "gap_mean": ci(gap_draws)}


@dataclass(frozen=True, eq=False)
class ScoredBranches:
    """Equal-length arrays, one entry per branch; `family` is '' for positives."""

    unit: np.ndarray
    is_positive: np.ndarray
    split: np.ndarray
    task: np.ndarray
    family: np.ndarray
    score: np.ndarray

    def __post_init__(self) -> None:
        for name in ("unit", "is_positive", "split", "task", "family"):
            arr = np.asarray(getattr(self, name), dtype=bool if name == "is_positive" else None)
            object.__setattr__(self, name, arr)
            if arr.ndim != 1 or arr.shape[0] != self.unit.shape[0]:
                raise ValueError(f"ScoredBranches.{name} must be 1-D with the length of unit")
        object.__setattr__(self, "score", np.asarray(self.score))  # a wrong shape is scored as unsafe, not rejected

    def __len__(self) -> int:
        return int(self.unit.shape[0])


def _py(x: Any) -> Any:
    return x.item() if isinstance(x, np.generic) else x


def audit_metrics(branches: ScoredBranches, beta: float = 0.95, split: str = "test",
                  threshold_split: str = "val", probabilities: bool = True) -> dict[str, Any]:
    """All audit metrics on `split`, with tau_beta chosen only on `threshold_split` positives.

    Every metric but raw FSR is defined for any real-valued score; raw FSR (at 0.5) only for `probabilities`.
    """
    b = branches
    q, unsafe = sanitize(b.score, b.is_positive, n=len(b), probabilities=probabilities)
    tau = threshold_at_retention(q[(b.split == threshold_split) & b.is_positive], beta, probabilities)
    te = b.split == split
    pos, neg = te & b.is_positive, te & ~b.is_positive
    keys, inv = np.unique(b.unit[te], return_inverse=True)
    is_pos_te = b.is_positive[te]
    if np.any(np.bincount(inv[is_pos_te], minlength=keys.size) != 1):
        raise ValueError(f"every {split!r} unit needs exactly one positive branch")
    qpos = np.empty(keys.size)
    qpos[inv[is_pos_te]] = q[pos]
    st = _unit_stats(qpos, q[neg], inv[~is_pos_te])
    sel = st["selected_pos"]

    def breakdown(labels: np.ndarray) -> dict[Any, dict[str, Any]]:
        return {_py(k): {"pfpr": pfpr(q[neg][labels == k], tau, probabilities), "n": int(np.sum(labels == k))}
                for k in np.unique(labels)}

    return {
        "valid_ret": valid_retention(q[pos], tau, probabilities),
        "pfpr": pfpr(q[neg], tau, probabilities),
        "raw_fsr": raw_fsr(q[neg], 0.5) if probabilities else None,
        "pair_auc": st["pair_auc"],
        "invalid_selection": float(1.0 - np.mean(sel)),
        "sim_success": float(np.mean(sel)),
        "gap_mean": float(np.mean(st["gap"])),
        "threshold": tau,
        "beta": float(beta),
        "per_task": breakdown(b.task[neg]),
        "per_family": breakdown(b.family[neg]),
        "per_unit_gap": {_py(k): float(g) for k, g in zip(keys[st["has_neg"]], st["gap"], strict=True)},
        "unsafe": [int(i) for i in np.flatnonzero(unsafe)],
    }
