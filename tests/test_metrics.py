"""Tests for worldmodel_audit.evaluation.metrics (pure numpy; sklearn only as an oracle)."""

from __future__ import annotations

import ast
import json
import math
from pathlib import Path

import numpy as np
import pytest
from sklearn.metrics import roc_auc_score, roc_curve

from worldmodel_audit.evaluation import metrics as M

RNG_SEEDS = range(8)


def make_branches(pos_scores, neg_scores, split="test", tasks=None, families=None, val_pos=None):
    """One unit per positive score; neg_scores[i] are unit i's negatives; optional extra 'val' units."""
    unit, is_pos, spl, task, fam, score = [], [], [], [], [], []

    def add(u, p, s, t, f, q):
        unit.append(u), is_pos.append(p), spl.append(s), task.append(t), fam.append(f), score.append(q)

    for i, (qp, negs) in enumerate(zip(pos_scores, neg_scores, strict=True)):
        t = tasks[i] if tasks else "T"
        add(f"u{i}", True, split, t, "", qp)
        for j, qn in enumerate(negs):
            add(f"u{i}", False, split, t, families[i][j] if families else "F", qn)
    for i, qp in enumerate(val_pos if val_pos is not None else pos_scores):
        add(f"v{i}", True, "val", "T", "", qp)
    return M.ScoredBranches(unit=np.array(unit), is_positive=np.array(is_pos), split=np.array(spl),
                            task=np.array(task), family=np.array(fam), score=np.array(score, dtype=float))


def test_module_is_pure_numpy():
    tree = ast.parse(Path(M.__file__).read_text())
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert not mods & {"torch", "mani_skill", "sapien", "worldmodel_audit", "scipy", "sklearn"}
    assert all(isinstance(n, ast.ImportFrom) is False or n.level == 0 for n in ast.walk(tree))


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_auc_matches_sklearn_on_ties(seed):
    rng = np.random.default_rng(seed)
    pos = np.round(rng.uniform(0, 1, rng.integers(1, 40)), 1)
    neg = np.round(rng.uniform(0, 1, rng.integers(1, 40)) ** 2, 1)
    y = np.r_[np.ones(pos.size), np.zeros(neg.size)]
    if len(np.unique(y)) == 2:
        assert M.auc(pos, neg) == pytest.approx(roc_auc_score(y, np.r_[pos, neg]), abs=1e-12)


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_pair_auc_pools_pairs_brute_force(seed):
    rng = np.random.default_rng(seed)
    units = [(round(float(rng.uniform()), 1), np.round(rng.uniform(0, 1, rng.integers(1, 6)), 1)) for _ in range(15)]
    wins = [1.0 if p > n else 0.5 if p == n else 0.0 for p, negs in units for n in negs]
    assert M.pair_auc(units) == pytest.approx(np.mean(wins), abs=1e-12)
    b = make_branches([u[0] for u in units], [list(u[1]) for u in units])
    assert M.audit_metrics(b)["pair_auc"] == pytest.approx(np.mean(wins), abs=1e-12)


@pytest.mark.parametrize("seed", RNG_SEEDS)
@pytest.mark.parametrize("beta", [0.5, 0.8, 0.9, 0.95, 1.0])
def test_threshold_matches_roc_curve(seed, beta):
    rng = np.random.default_rng(seed)
    pos = np.round(rng.uniform(0, 1, rng.integers(1, 50)), 1)
    neg = np.round(rng.uniform(0, 1, 30), 1)
    _fpr, tpr, thr = roc_curve(np.r_[np.ones(pos.size), np.zeros(neg.size)], np.r_[pos, neg], drop_intermediate=False)
    expected = max(t for t, r in zip(thr, tpr, strict=True) if r >= beta - 1e-12 and np.isfinite(t))
    tau = M.threshold_at_retention(pos, beta)
    assert tau == expected
    assert np.mean(pos >= tau) >= beta
    assert np.mean(pos >= np.nextafter(tau, np.inf)) < beta


def test_threshold_rounding_and_edges():
    q = np.linspace(1.0, 0.05, 20)  # descending, distinct
    assert M.threshold_at_retention(q, 0.95) == q[18]  # k = 19, not 20
    assert M.threshold_at_retention(np.arange(100) / 100, 0.07) == 0.93  # 0.07 * 100 -> k = 7
    assert M.threshold_at_retention(q, 1.0) == q.min()
    assert M.threshold_at_retention([0.3], 0.95) == 0.3
    assert M.threshold_at_retention([0.3, 0.9], 0.5) == 0.9
    assert M.threshold_at_retention([0.3, 0.9], 0.51) == 0.3
    assert M.threshold_at_retention([0.4, 0.4, 0.4, 0.9], 0.5) == 0.4  # ties
    with pytest.raises(ValueError):
        M.threshold_at_retention([], 0.95)
    for bad in (0.0, 1.1, -0.5):
        with pytest.raises(ValueError):
            M.threshold_at_retention([0.5], bad)


def test_unsafe_validation_positives_never_retained():
    assert M.threshold_at_retention([np.nan, 0.9, 0.8, 0.7], 0.75) == 0.7
    assert M.threshold_at_retention([np.nan, np.inf, 0.8, 0.7], 0.75) == -np.inf  # beta unreachable: accept all
    assert M.valid_retention([np.nan, 0.9], -np.inf) == 0.5


def test_rates():
    assert M.valid_retention([0.1, 0.5, 0.9], 0.5) == pytest.approx(2 / 3)
    assert M.pfpr([0.1, 0.5, 0.49], 0.5) == pytest.approx(1 / 3)
    assert M.raw_fsr([0.1, 0.5, 0.7, 0.2]) == 0.5
    assert M.raw_fsr([0.1, 0.5, 0.7, 0.2], threshold=0.6) == 0.25
    for f in (M.valid_retention, M.pfpr):
        with pytest.raises(ValueError):
            f([], 0.5)


@pytest.mark.parametrize("c", [0.0, 0.37, 1.0])
def test_constant_scorer(c):
    b = make_branches([c] * 5, [[c, c]] * 5)
    r = M.audit_metrics(b)
    assert r["threshold"] == c and r["pfpr"] == 1.0 and r["valid_ret"] == 1.0
    assert r["pair_auc"] == 0.5 and r["gap_mean"] == 0.0 and r["invalid_selection"] == 0.0


def test_label_oracle():
    b = make_branches([1.0] * 4, [[0.0], [0.0, 0.0], [0.0] * 3, [0.0]], families=[["a"], ["a", "b"], ["b"] * 3, ["c"]])
    r = M.audit_metrics(b)
    assert set(r) == {"valid_ret", "pfpr", "raw_fsr", "pair_auc", "invalid_selection", "sim_success", "gap_mean",
                      "threshold", "beta", "per_task", "per_family", "per_unit_gap", "unsafe"}
    assert (r["pfpr"], r["raw_fsr"], r["gap_mean"], r["invalid_selection"], r["sim_success"], r["pair_auc"]) == (
        0.0, 0.0, 1.0, 0.0, 1.0, 1.0)
    assert r["valid_ret"] == 1.0 and r["threshold"] == 1.0 and r["beta"] == 0.95 and r["unsafe"] == []
    assert r["per_family"] == {"a": {"pfpr": 0.0, "n": 2}, "b": {"pfpr": 0.0, "n": 4}, "c": {"pfpr": 0.0, "n": 1}}
    assert r["per_unit_gap"] == {"u0": 1.0, "u1": 1.0, "u2": 1.0, "u3": 1.0}
    json.dumps(r)


def test_tie_rule_and_gap():
    units = [(0.6, [0.6, 0.2]), (0.5, [0.7]), (0.9, [0.1, 0.3])]
    assert M.invalid_selection(units) == pytest.approx(1 / 3)
    assert M.sim_success(units) == pytest.approx(2 / 3)
    np.testing.assert_allclose(M.score_gaps(units), [0.0, -0.2, 0.6])
    assert M.gap_mean(units) == pytest.approx(0.4 / 3)
    r = M.audit_metrics(make_branches([u[0] for u in units], [u[1] for u in units]))
    assert r["per_unit_gap"] == pytest.approx({"u0": 0.0, "u1": -0.2, "u2": 0.6})
    assert r["invalid_selection"] == pytest.approx(1 / 3) and r["sim_success"] == pytest.approx(2 / 3)


def test_breakdowns_use_global_threshold():
    b = make_branches([0.8, 0.8, 0.8], [[0.9, 0.1], [0.5], [0.85]], tasks=["A", "A", "B"],
                      families=[["x", "y"], ["y"], ["x"]])
    r = M.audit_metrics(b)
    assert r["threshold"] == 0.8 and r["pfpr"] == 0.5
    assert r["per_task"] == {"A": {"pfpr": pytest.approx(1 / 3), "n": 3}, "B": {"pfpr": 1.0, "n": 1}}
    assert r["per_family"] == {"x": {"pfpr": 1.0, "n": 2}, "y": {"pfpr": 0.0, "n": 2}}


def test_threshold_only_from_threshold_split():
    b = make_branches([0.2, 0.2], [[0.1], [0.5]], val_pos=[0.9, 0.9])
    r = M.audit_metrics(b)
    assert r["threshold"] == 0.9 and r["valid_ret"] == 0.0 and r["pfpr"] == 0.0


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1.5, -0.1])
def test_unsafe_negative_is_false_success(bad):
    assert M.pfpr([bad, 0.0], 0.99) == 0.5 and M.raw_fsr([bad]) == 1.0
    units = [(0.9, [bad, 0.1]), (0.9, [0.1])]
    assert M.invalid_selection(units) == 0.5 and M.pair_auc(units) == pytest.approx(2 / 3)
    np.testing.assert_array_equal(M.score_gaps(units), [-1.0, 0.8])
    b = make_branches([0.9, 0.9], [[bad, 0.1], [0.1]])
    r = M.audit_metrics(b)
    assert r["unsafe"] == [1] and r["pfpr"] == pytest.approx(1 / 3) and r["invalid_selection"] == 0.5
    assert r["per_unit_gap"]["u0"] == -1.0 and all(math.isfinite(v) for v in (r["gap_mean"], r["pair_auc"]))


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf, 1.5, -0.1])
def test_unsafe_positive_not_retained_and_loses(bad):
    assert M.valid_retention([bad, 0.5], 0.0) == 0.5
    units = [(bad, [0.0]), (0.9, [0.1])]
    assert M.invalid_selection(units) == 0.5 and M.pair_auc(units) == 0.5
    np.testing.assert_array_equal(M.score_gaps(units), [-1.0, 0.8])
    b = make_branches([bad, 0.9], [[0.0], [0.1]], val_pos=[0.5, 0.5])
    r = M.audit_metrics(b)
    assert r["unsafe"] == [0] and r["valid_ret"] == 0.5 and r["invalid_selection"] == 0.5


def test_wrong_shape_is_unsafe():
    clean, unsafe = M.sanitize(np.zeros((3, 1)), positive=False, n=3)
    assert unsafe.all() and np.all(clean == np.inf)
    clean, unsafe = M.sanitize([0.1, 0.2], positive=[True, False, False], n=3)
    assert unsafe.all() and clean[0] == -np.inf and clean[2] == np.inf
    assert M.sanitize([[0.1, 0.2], [0.3]])[1].all()
    assert M.sanitize(["0.5", "x"])[1].all()
    b = make_branches([0.9], [[0.1]])
    b2 = M.ScoredBranches(b.unit, b.is_positive, b.split, b.task, b.family, b.score[:, None])
    r = M.audit_metrics(b2)
    assert r["unsafe"] == [0, 1, 2] and r["pfpr"] == 1.0 and r["threshold"] == -np.inf and r["valid_ret"] == 0.0


def test_sanitize_keeps_safe_scores():
    clean, unsafe = M.sanitize([0.0, 0.5, 1.0, np.nan], positive=[False, False, False, True])
    np.testing.assert_array_equal(clean, [0.0, 0.5, 1.0, -np.inf])
    np.testing.assert_array_equal(unsafe, [False, False, False, True])


def test_malformed_units_raise():
    b = make_branches([0.9], [[0.1]])
    dup = M.ScoredBranches(np.array(["u0"] * 4), np.array([True, True, False, True]), np.array(["test"] * 3 + ["val"]),
                           np.array(["T"] * 4), np.array(["", "", "F", ""]), np.array([0.9, 0.8, 0.1, 0.5]))
    with pytest.raises(ValueError):
        M.audit_metrics(dup)
    with pytest.raises(ValueError):
        M.ScoredBranches(b.unit, b.is_positive[:1], b.split, b.task, b.family, b.score)
    with pytest.raises(ValueError):
        M.pair_auc([(0.5, [])])


def test_unit_without_negatives_only_in_retention():
    b = make_branches([0.9, 0.3], [[0.1], []])
    r = M.audit_metrics(b, beta=1.0)
    assert r["valid_ret"] == 1.0 and r["per_unit_gap"] == {"u0": pytest.approx(0.8)} and r["sim_success"] == 1.0


@pytest.mark.parametrize(("p", "dof", "expected"), [(0.975, 1, 12.7062047362), (0.975, 2, 4.3026527297),
                                                     (0.975, 4, 2.7764451052), (0.975, 9, 2.2621571628),
                                                     (0.975, 30, 2.0422724563), (0.975, 1000, 1.9623390808),
                                                     (0.95, 5, 2.0150483733)])
def test_t_quantile(p, dof, expected):
    assert M.t_quantile(p, dof) == pytest.approx(expected, abs=1e-8)


def test_mean_ci95():
    m, h = M.mean_ci95([1.0, 2.0, 3.0, 4.0, 5.0])
    assert m == 3.0 and h == pytest.approx(2.7764451052 * math.sqrt(2.5) / math.sqrt(5), abs=1e-9)
    assert M.mean_ci95([0.4, 0.6]) == pytest.approx((0.5, 12.7062047362 * math.sqrt(0.02) / math.sqrt(2)))
    assert M.mean_ci95([0.7]) == (0.7, 0.0)
    assert M.mean_ci95([0.2, 0.2, 0.2]) == pytest.approx((0.2, 0.0), abs=1e-12)
    for bad in ([], [0.1, np.nan]):
        with pytest.raises(ValueError):
            M.mean_ci95(bad)


@pytest.mark.parametrize("seed", RNG_SEEDS)
def test_objective_metrics_are_invariant_to_an_affine_rescale(seed):
    """An `objective` score on any scale (e.g. a negative distance) gives the probability score's metrics."""
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.2, 1, 12)
    negs = [rng.uniform(0, 1, rng.integers(1, 4)) for _ in pos]
    ref = M.audit_metrics(make_branches(pos, negs, val_pos=rng.uniform(0.2, 1, 10)))
    rng = np.random.default_rng(seed)
    pos = rng.uniform(0.2, 1, 12)
    negs = [rng.uniform(0, 1, rng.integers(1, 4)) for _ in pos]
    val = rng.uniform(0.2, 1, 10)
    shifted = M.audit_metrics(make_branches(10 * pos - 30, [10 * n - 30 for n in negs], val_pos=10 * val - 30),
                              probabilities=False)
    for key in ("valid_ret", "pfpr", "pair_auc", "invalid_selection", "per_task", "per_family"):
        assert shifted[key] == ref[key], key
    assert shifted["raw_fsr"] is None and shifted["threshold"] == pytest.approx(10 * ref["threshold"] - 30)


@pytest.mark.parametrize("seed", range(6))
def test_spearman_matches_scipy_with_ties(seed: int) -> None:
    from scipy.stats import spearmanr  # oracle only

    rng = np.random.default_rng(seed)
    x, y = rng.integers(0, 4, 15), rng.integers(0, 6, 15) + 0.5 * rng.integers(0, 2, 15)
    assert M.spearman(x, y) == pytest.approx(spearmanr(x, y).statistic, abs=1e-12)
    np.testing.assert_allclose(M.ranks([3, 1, 3, 2]), [3.5, 1.0, 3.5, 2.0])


def test_spearman_bootstrap_is_seeded_and_none_where_a_side_is_constant() -> None:
    x = np.arange(20.0)
    a, b = M.spearman_bootstrap(x, x ** 3), M.spearman_bootstrap(x, x ** 3)
    assert a == b and a["rho"] == 1.0 and a["ci95"] == [1.0, 1.0] and a["n"] == 20
    assert M.spearman_bootstrap(x, -x)["rho"] == -1.0
    flat = M.spearman_bootstrap(x, np.zeros(20))
    assert flat["rho"] is None and flat["ci95"] is None and flat["degenerate_resamples"] == flat["resamples"]
