"""The simulator adapter on real ManiSkill: determinism, experts, predicates, input checks."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import requires_sim

from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.tasks import get_task

pytestmark = [requires_sim, pytest.mark.sim]


@pytest.fixture(scope="module")
def stack():
    from worldmodel_audit.sim.simulator import Simulator

    with Simulator(get_task("StackCube-v1")) as sim:
        yield sim


def test_replay_is_bitwise_deterministic(stack) -> None:
    plan = stack.run_expert(3)
    a = stack.replay(3, plan.actions)
    stack.replay(4, plan.actions)  # another seed in between must not leak state
    b = stack.replay(3, plan.actions)
    assert fmt.data_sha256(fmt.rollout_arrays(a)) == fmt.data_sha256(fmt.rollout_arrays(b))
    assert a.init_state_sha256 == stack.reset(3).init_state_sha256


def test_replay_does_not_depend_on_the_previous_episode() -> None:
    # With a plain reset, PhysX contact caches and drive targets from the previous episode (here: its final
    # gripper command) made this seed's rollout diverge at the first contact.
    from worldmodel_audit.sim.simulator import Simulator

    with Simulator(get_task("PushCube-v1")) as push:
        plan = push.run_expert(40)
        reference = fmt.data_sha256(fmt.rollout_arrays(push.replay(40, plan.actions)))
        for grip in (1.0, -1.0, 1.0):
            other = np.zeros((50, 4), np.float32)
            other[:, 3] = grip
            push.replay(0, other)
            assert fmt.data_sha256(fmt.rollout_arrays(push.replay(40, plan.actions))) == reference


def test_expert_succeeds_and_records_phases_and_predicates(stack) -> None:
    plan = stack.run_expert(5)
    assert [p.name for p in plan.phases][:6] == ["approach", "descend", "grasp", "lift", "transport", "place"]
    r = stack.replay(5, plan.actions)
    assert r.succeeded and r.obs.shape == (51, 48) and r.success.shape == (50,)
    assert set(r.predicates) == {"is_cubeA_grasped", "is_cubeA_on_cubeB", "is_cubeA_static"}
    assert r.predicates["is_cubeA_grasped"].any() and not r.predicates["is_cubeA_grasped"][-1]
    assert set(r.env_states) >= {"actors/cubeA", "actors/cubeB"}


def test_no_release_fails_while_grasped(stack) -> None:
    from worldmodel_audit.interventions import get_operator

    plan = stack.run_expert(5)
    r = stack.replay(5, get_operator("no-release-stack").apply(plan, {"closed_steps": 50}))
    assert not r.succeeded and r.predicates["is_cubeA_grasped"][-1]


def test_wrong_action_shape_is_a_clear_error(stack) -> None:
    with pytest.raises(AuditError, match=r"shape \(10, 4\), expected \(50, 4\)"):
        stack.replay(0, np.zeros((10, 4), np.float32))


def test_unknown_backend() -> None:
    from worldmodel_audit.sim.simulator import resolve_sim_backend

    with pytest.raises(AuditError, match="unknown sim backend"):
        resolve_sim_backend("tpu")
    assert resolve_sim_backend("cpu") == "cpu"


def test_the_observation_layout_covers_every_stored_observation_entry() -> None:
    from worldmodel_audit.dataset import format as fmt
    from worldmodel_audit.sim.pool import simulator_for

    ref = fmt.load(fmt.REFERENCE_SET)
    for env_id in ref.env_ids:
        parts = simulator_for(env_id).observation_layout()
        assert [lo for _, lo, _ in parts][1:] == [hi for _, _, hi in parts][:-1]  # contiguous slices
        width = next(b for b in ref.branches if b.env_id == env_id).obs.shape[1]
        assert parts[-1][2] == width and parts[0][:2] == ("agent/qpos", 0)
