"""The simulator's multi-env path (what the GPU backend runs), on a toy vectorised env, and its refusals on CPU.

No GPU is needed: `ToyVecEnv` stands in for a ManiSkill GPU env (batched tensors, partial resets by `env_idx`),
with toy kinematics in place of physics, so the batching itself — chunking, padding, per-env starts and slicing —
is checked against one-env replays of the same toy.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from worldmodel_audit.core.errors import AuditError, SimulatorUnavailable
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.sim.simulator import Simulator
from worldmodel_audit.tasks.base import Task, move_towards

HORIZON = 8


class ToyVecEnv:
    """num_envs points, each pushed by its own actions toward its own goal; seeded resets, per env or all."""

    def __init__(self, num_envs: int):
        self.num_envs, self.unwrapped, self.device = num_envs, self, torch.device("cpu")
        self.pos, self.goal = np.zeros((num_envs, 3)), np.zeros((num_envs, 3))
        self.resets: list[tuple[int, list[int]]] = []
        self.actions: list[np.ndarray] = []

    @property
    def cube(self) -> SimpleNamespace:
        return SimpleNamespace(pose=SimpleNamespace(p=torch.tensor(self.pos)))

    @property
    def goal_site(self) -> SimpleNamespace:
        return SimpleNamespace(pose=SimpleNamespace(p=torch.tensor(self.goal)))

    def _obs(self) -> torch.Tensor:
        return torch.tensor(np.concatenate([self.pos, self.goal], axis=1), dtype=torch.float32)

    def reset(self, seed: int, options: dict) -> tuple[torch.Tensor, dict]:
        rows = [int(i) for i in options["env_idx"]] if "env_idx" in options else list(range(self.num_envs))
        rng = np.random.default_rng(seed)
        for r in rows:
            self.pos[r], self.goal[r] = rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.1, 0.1, 3)
        self.resets.append((seed, rows))
        return self._obs(), {}

    def step(self, action: np.ndarray) -> tuple:
        action = np.asarray(action, np.float32).reshape(self.num_envs, 4)
        self.actions.append(action.copy())
        self.pos += 0.1 * action[:, :3]  # METRES_PER_ACTION_UNIT, as the experts assume
        near = torch.tensor(np.linalg.norm(self.pos - self.goal, axis=1) < 0.03)
        info = {"success": near, "is_gripping": torch.tensor(action[:, 3] > 0)}
        return self._obs(), torch.zeros(self.num_envs), near, torch.zeros(self.num_envs, dtype=torch.bool), info

    def get_state(self) -> torch.Tensor:
        return torch.tensor(np.concatenate([self.pos, self.goal], axis=1))

    def get_state_dict(self) -> dict:
        return {"actors": {"cube": torch.tensor(self.pos), "goal": torch.tensor(self.goal)}}


class _Reach:
    def act(self, scene) -> tuple[np.ndarray, str]:
        return move_towards(scene["cube"], scene["goal"], 1.0), "reach"


TOY = Task(env_id="Toy-v1", bodies={"cube": "cube", "goal": "goal_site"}, goal_body="goal", make_expert=_Reach,
           phases=("reach",), operators=(), predicates=("is_gripping",),
           derived_predicates={"cube_left_of_goal": lambda s: bool(s["cube"][0] < s["goal"][0])}, horizon=HORIZON)


def toy_simulator(num_envs: int) -> Simulator:
    """num_envs = 1: the CPU path (one env, full resets); more: what Simulator(TOY, "gpu", num_envs) would hold."""
    sim = Simulator(TOY)
    sim.num_envs, sim._env = num_envs, ToyVecEnv(num_envs)
    if num_envs > 1:
        sim.sim_backend = "gpu"
    return sim


def digest(rollout) -> str:
    return fmt.data_sha256(fmt.rollout_arrays(rollout))


def test_batched_replays_equal_one_env_replays() -> None:
    seeds = [4, 1, 4, 9, 2, 7, 3]
    actions = [np.random.default_rng(i).uniform(-1, 1, (HORIZON, 4)).astype(np.float32) for i in range(7)]
    batched = toy_simulator(3).replay_many(seeds, actions)
    one = toy_simulator(1)
    singles = [one.replay(s, a) for s, a in zip(seeds, actions, strict=True)]
    assert [digest(r) for r in batched] == [digest(r) for r in singles]
    assert [r.init_state_sha256 for r in batched] == [r.init_state_sha256 for r in singles]
    assert all(np.array_equal(b.goal, s.goal) for b, s in zip(batched, singles, strict=True))
    assert set(batched[0].predicates) == {"is_gripping", "cube_left_of_goal"}


def test_batches_reset_each_env_with_its_own_seed_and_pad_with_zero_actions() -> None:
    sim = toy_simulator(3)
    actions = [np.ones((HORIZON, 4), np.float32)] * 5
    sim.replay_many([10, 11, 12, 13, 14], actions)
    assert sim.env.resets == [(10, [0]), (11, [1]), (12, [2]), (13, [0]), (14, [1]), (14, [2])]
    last_batch = sim.env.actions[HORIZON:]
    assert all((a[:2] == 1).all() and (a[2] == 0).all() for a in last_batch)
    assert sim.steps_taken == 5 * HORIZON  # padding envs are not counted


def test_batched_experts_equal_one_env_experts() -> None:
    seeds = [0, 5, 6, 8, 11]
    plans = toy_simulator(2).run_experts(seeds)
    one = toy_simulator(1)
    for seed, plan in zip(seeds, plans, strict=True):
        single = one.run_expert(seed)
        assert np.array_equal(plan.actions, single.actions) and plan.to_json() == single.to_json()
    assert toy_simulator(1).replay(5, plans[1].actions).succeeded


def test_replay_many_checks_its_arguments() -> None:
    sim = toy_simulator(2)
    with pytest.raises(AuditError, match="2 seeds but 1 action sequences"):
        sim.replay_many([0, 1], [np.zeros((HORIZON, 4), np.float32)])
    with pytest.raises(AuditError, match=r"shape \(3, 4\)"):
        sim.replay_many([0], [np.zeros((3, 4), np.float32)])


def test_cpu_backend_runs_one_env() -> None:
    with pytest.raises(AuditError, match="CPU physics backend runs one env per process"):
        Simulator(TOY, sim_backend="cpu", num_envs=4)


@pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")
def test_gpu_backend_without_cuda_is_a_clear_error(tmp_path) -> None:
    from conftest import synthetic_set, wmaudit

    from worldmodel_audit.dataset.build import BuildConfig, Builder
    from worldmodel_audit.dataset.verify import verify

    with pytest.raises(SimulatorUnavailable, match="GPU physics needs an NVIDIA GPU"):
        Simulator(TOY, sim_backend="gpu")
    with pytest.raises(SimulatorUnavailable, match="only replayed on GPU physics"):
        Builder(BuildConfig(tasks=("PushCube-v1",), bases_per_task=1, sim_backend="gpu"), tmp_path / "out")
    gpu_set = fmt.load(synthetic_set(tmp_path / "gpu-set", backend="gpu"))
    assert gpu_set.sim_backend == "gpu"
    with pytest.raises(SimulatorUnavailable, match="CPU physics differs"):
        verify(gpu_set)
    proc = wmaudit("verify", "--set", str(gpu_set.path))
    assert proc.returncode != 0 and "GPU physics needs an NVIDIA GPU" in proc.stderr
    assert "Traceback" not in proc.stderr


def test_num_envs_is_refused_on_the_cpu_backend() -> None:
    from worldmodel_audit.sim.pool import batch_size

    assert batch_size("cpu") == 1
    with pytest.raises(AuditError, match="--num-envs 8: the CPU physics backend"):
        batch_size("cpu", 8)
