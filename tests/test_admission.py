"""Every exclusion reason, split assignment and initial-state de-duplication (no simulator)."""

from __future__ import annotations

import pytest
from conftest import make_rollout

from worldmodel_audit.dataset import admission as adm
from worldmodel_audit.dataset.admission import Candidate


def cand(rollout, op: str = "op") -> Candidate:
    return Candidate(op, "contact", {"x": 1}, rollout)


def test_failing_positive_is_b_pos() -> None:
    d = adm.decide_base("T", 3, make_rollout(success=False), make_rollout(success=False))
    assert d.positive is None and [e.reason for e in d.exclusions] == [adm.B_POS]


def test_base_solved_by_holding_still_is_trivial() -> None:
    d = adm.decide_base("T", 3, make_rollout(success=True), make_rollout(success=True))
    assert d.positive is None and [e.reason for e in d.exclusions] == [adm.TRIVIAL]


def test_candidates_are_admitted_only_when_they_fail_from_the_same_start() -> None:
    pos = make_rollout(success=True)
    d = adm.decide_base("T", 3, pos, make_rollout(success=False))
    d = adm.admit_candidates(d, [
        cand(make_rollout(success=False), "ok"),
        cand(make_rollout(success=True), "still-succeeds"),
        cand(make_rollout(success=False, digest="b" * 64), "other-start"),
        cand(make_rollout(success=False, goal=(0.1, 0.2, 0.31)), "other-goal"),
    ])
    assert d.admitted and [c.operator for c in d.negatives] == ["ok"]
    reasons = {e.operator: e.reason for e in d.exclusions}
    assert reasons == {"still-succeeds": adm.B_NEG, "other-start": adm.B_RESET, "other-goal": adm.B_GOAL}


def test_base_without_any_verified_negative_is_excluded() -> None:
    d = adm.decide_base("T", 3, make_rollout(success=True), None)
    d = adm.admit_candidates(d, [cand(make_rollout(success=True))])
    assert not d.admitted and d.positive is None
    assert [e.reason for e in d.exclusions] == [adm.B_NEG, adm.NO_NEGATIVE]


def test_repeated_initial_state_is_b_split() -> None:
    kept, repeated = adm.first_of_each_start([(0, "a"), (1, "b"), (2, "a"), (3, "c"), (4, "b")])
    assert kept == [0, 1, 3] and repeated == [2, 4]


@pytest.mark.parametrize(("n", "expected"), [(50, (35, 8, 7)), (1, (1, 0, 0)), (10, (7, 2, 1))])
def test_split_counts(n: int, expected: tuple[int, int, int]) -> None:
    assert adm.split_counts(n, (0.70, 0.16, 0.14)) == expected


def test_assign_splits_is_deterministic_and_a_partition() -> None:
    seeds = list(range(100, 150))
    a = adm.assign_splits(seeds, (0.70, 0.16, 0.14), salt=7)
    assert a == adm.assign_splits(seeds, (0.70, 0.16, 0.14), salt=7)
    assert sorted(a) == seeds
    assert sorted(a.values()).count("train") == 35 and list(a.values()).count("test") == 7
    assert a != adm.assign_splits(seeds, (0.70, 0.16, 0.14), salt=8)


def test_every_reason_is_named_once() -> None:
    assert len(set(adm.REASONS)) == len(adm.REASONS)


class _ScriptedSim:
    """Stands in for the simulator in builder-logic tests: fixed plan, fixed replay outcomes; `flaky` actions succeed
    when replayed from a perturbed start (what the fragility check replays)."""

    def __init__(self, plan, succeed: bool, flaky=None) -> None:
        from worldmodel_audit.tasks import get_task

        self.plan, self.succeed, self.steps_taken, self.flaky = plan, succeed, 0, flaky
        self.task, self.perturbed_replays = get_task("PickCube-v1"), 0

    def run_experts(self, seeds):
        return [self.plan for _ in seeds]

    def perturbable(self):
        return {"actors/cube": slice(0, 7)}

    def replay_many(self, seeds, actions, starts=None):
        starts = starts or [None] * len(seeds)
        self.perturbed_replays += sum(s is not None for s in starts)
        from dataclasses import replace

        def success(a, start) -> bool:
            flips = start is not None and self.flaky is not None and bool((a == self.flaky).all())
            return self.succeed or bool((a == self.plan.actions).all()) or flips

        return [replace(make_rollout(s, success=success(a, start)), actions=a)
                for s, a, start in zip(seeds, actions, starts, strict=True)]


def test_operator_whose_phase_the_plan_lacks_is_b_not_applicable() -> None:
    import numpy as np

    from worldmodel_audit.dataset.build import run_unit
    from worldmodel_audit.tasks import get_task
    from worldmodel_audit.tasks.plan import Plan

    actions = np.full((50, 4), 0.25, np.float32)  # replaying the plan succeeds, any other actions fail
    plan = Plan.from_labels(actions, ["approach"] * 50)  # the expert never reached the grasp
    decision, _ = run_unit(_ScriptedSim(plan, succeed=False), get_task("PickCube-v1"), 3)
    reasons = {e.operator: e.reason for e in decision.exclusions}
    assert reasons["open-lift"] == adm.NOT_APPLICABLE and reasons["goal-shift"] == adm.NOT_APPLICABLE
    assert "late-jitter" not in reasons  # it edits the last steps, whatever the phases
    assert [c.operator for c in decision.negatives] == ["late-jitter"]


def test_a_negative_whose_label_flips_from_a_perturbed_start_is_b_fragile() -> None:
    import numpy as np

    from worldmodel_audit.dataset.build import run_unit
    from worldmodel_audit.interventions import get_operator
    from worldmodel_audit.tasks import get_task
    from worldmodel_audit.tasks.plan import Plan

    plan = Plan.from_labels(np.full((50, 4), 0.25, np.float32), ["approach"] * 50)
    jitter = get_operator("late-jitter").apply(plan, get_operator("late-jitter").build_grid[0],
                                               np.zeros(3, np.float32), np.zeros(3, np.float32))
    sim = _ScriptedSim(plan, succeed=False, flaky=jitter)
    decision, _ = run_unit(sim, get_task("PickCube-v1"), 3, draws=2)
    assert sim.perturbed_replays == 2 * 2  # the positive and its one negative, two draws each
    reasons = [(e.operator, e.reason) for e in decision.exclusions]
    assert ("late-jitter", adm.B_FRAGILE) in reasons and (None, adm.NO_NEGATIVE) in reasons
    assert not decision.admitted
    steady, _ = run_unit(_ScriptedSim(plan, succeed=False), get_task("PickCube-v1"), 3, draws=2)
    assert [c.operator for c in steady.negatives] == ["late-jitter"]
    none, _ = run_unit(counted := _ScriptedSim(plan, succeed=False, flaky=jitter), get_task("PickCube-v1"), 3, draws=0)
    assert none.admitted and counted.perturbed_replays == 0  # --fragility-draws 0: no check


def test_random_candidate_that_succeeds_is_b_random_success(tmp_path) -> None:
    import numpy as np

    from worldmodel_audit.dataset import build
    from worldmodel_audit.sim import pool
    from worldmodel_audit.tasks.plan import Plan

    sim = _ScriptedSim(Plan.from_labels(np.zeros((50, 4), np.float32), ["approach"] * 50), succeed=True)
    pool._SIMULATORS[("PushCube-v1", "cpu", 1, False, "state", None)] = sim
    try:
        job = build.Job("random", "PushCube-v1", 5, 0)
        build._run_job(job, tmp_path)
        meta, branches = build._load_shard(job.shard(tmp_path))
    finally:
        del pool._SIMULATORS[("PushCube-v1", "cpu", 1, False, "state", None)]
    assert meta["branches"] == [] and branches == []
    assert [e["reason"] for e in meta["exclusions"]] == [adm.RANDOM_SUCCEEDED] * build.RANDOM_ATTEMPTS


def test_a_conversion_keeps_units_whose_positive_and_some_failure_hold(tmp_path) -> None:
    """Converted replays that change: a positive drops its unit (B_convert_pos), a failing branch itself (B_convert),
    and a unit left with no failure goes too (B_no_negative); the bitwise count compares everything but actions."""
    from conftest import synthetic_set

    from worldmodel_audit.dataset import format as fmt
    from worldmodel_audit.dataset.convert import Replayed, decide

    aset = fmt.load(synthetic_set(tmp_path / "set"), stamp_cache=None)
    changed = {("Fake-v1-seed0000", "positive"), ("Fake-v1-seed0001", "op0"), ("Fake-v1-seed0002", "op0"),
               ("Fake-v1-seed0002", "op1")}
    replayed = {(b.env_id, b.episode_id): Replayed(b.env_id, b.episode_id, dict(b.arrays),
                                                   b.success != ((b.unit_id, b.operator or b.role) in changed),
                                                   b.init_state_sha256, [float(x) for x in b.goal])
                for b in aset.branches}
    conv, kept, excluded = decide(aset, replayed, "pd_joint_pos")
    assert [(b.unit_id, b.operator) for b in kept] == [("Fake-v1-seed0001", None), ("Fake-v1-seed0001", "op1")]
    assert sorted(x.reason for x in excluded) == sorted([adm.B_CONVERT_POS, adm.B_CONVERT, adm.B_CONVERT,
                                                        adm.B_CONVERT, adm.NO_NEGATIVE])
    assert conv.kept["contact"] == 1 and conv.replayed["contact"] == 6 and conv.label_agree["contact"] == 3
    assert conv.bitwise["positive"] == conv.kept["positive"] == 1
