"""The simulator adapter: the only module that imports ManiSkill/SAPIEN.

Labels always come from a full replay from `reset(seed)`: seeded resets and replays are bitwise
deterministic here, while restoring a mid-trajectory state is not exact.
"""

from __future__ import annotations

import gc
import hashlib
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cache
from typing import Any

import numpy as np

from worldmodel_audit.errors import AuditError, SimulatorUnavailable
from worldmodel_audit.plan import Plan
from worldmodel_audit.rollout import Rollout
from worldmodel_audit.tasks.base import Scene, Task

SIM_BACKENDS = ("auto", "cpu", "gpu")
RESET_OPTIONS = {"reconfigure": True}
GC_EVERY_RECONFIGURES = 32
SETUP_HINT = "run `make setup` (installs Mesa >= 24 lavapipe from bookworm-backports and ManiSkill)"


@dataclass(frozen=True)
class ResetState:
    """What reset(seed) gives: the first observation, the flat env state, its hash and the goal."""

    obs: np.ndarray
    env_state: np.ndarray
    init_state_sha256: str
    goal: np.ndarray


def state_hash(env_state: np.ndarray) -> str:
    """sha256 of a flat env state as float32 bytes (with -0.0 folded into 0.0)."""
    flat = np.ascontiguousarray(np.asarray(env_state, dtype=np.float32).ravel() + np.float32(0.0))
    return hashlib.sha256(flat.tobytes()).hexdigest()


class _PeriodicGC:
    """Stands in for `gc` inside ManiSkill's env module: its scene teardown runs a full `gc.collect()`
    (≈ 140 ms of a ≈ 200 ms reconfigure here); one real collection every `every` calls bounds memory alike."""

    def __init__(self, every: int = GC_EVERY_RECONFIGURES):
        self.every = every
        self.calls = 0

    def collect(self, *args: Any, **kwargs: Any) -> int:
        self.calls += 1
        return gc.collect(*args, **kwargs) if self.calls % self.every == 0 else 0


@cache
def _maniskill() -> Any:
    """Import ManiSkill once per process (≈ 3 s), with the runtime dir SAPIEN's Vulkan loader wants."""
    if not os.environ.get("XDG_RUNTIME_DIR"):
        os.environ["XDG_RUNTIME_DIR"] = tempfile.mkdtemp(prefix="wmaudit-xdg-")
    try:
        import gymnasium
        import mani_skill.envs  # noqa: F401  (registers the environments)
    except Exception as exc:  # ImportError, or SAPIEN failing to find a Vulkan device
        raise SimulatorUnavailable(f"cannot import ManiSkill ({exc}); {SETUP_HINT}") from exc
    import mani_skill.envs.sapien_env as sapien_env

    sapien_env.gc = _PeriodicGC()
    return gymnasium


def resolve_sim_backend(name: str = "auto") -> str:
    """Map auto|cpu|gpu to a ManiSkill sim backend: GPU physics only where CUDA is present."""
    if name not in SIM_BACKENDS:
        raise AuditError(f"unknown sim backend {name!r}; choose from {', '.join(SIM_BACKENDS)}")
    if name != "auto":
        return name
    import torch

    return "gpu" if torch.cuda.is_available() else "cpu"


def limit_threads() -> None:
    """One torch thread per simulator process: the CPU backend parallelises across processes."""
    import torch

    torch.set_num_threads(1)


def _to_numpy(x: Any) -> np.ndarray:
    if hasattr(x, "detach"):
        x = x.detach().cpu().numpy()
    return np.asarray(x)


def _flag(x: Any) -> bool:
    return bool(_to_numpy(x).reshape(-1)[0])


def _flatten_state_dict(state: dict, prefix: str = "") -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    for key, value in state.items():
        if isinstance(value, dict):
            out.update(_flatten_state_dict(value, f"{prefix}{key}/"))
        else:
            out[f"{prefix}{key}"] = _to_numpy(value)[0].astype(np.float32)
    return out


def _resolve(obj: Any, path: str) -> Any:
    for part in path.split("."):
        obj = getattr(obj, part)
    return obj


class Simulator:
    """One ManiSkill env for one task, created lazily; reset, run an expert, replay actions."""

    def __init__(self, task: Task, sim_backend: str = "cpu", render: bool = False):
        self.task = task
        self.sim_backend = resolve_sim_backend(sim_backend)
        self.render = render
        self._env: Any = None
        self.steps_taken = 0

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The gym.make keyword arguments, as ManiSkill's trajectory JSON records them."""
        render_backend = "gpu" if self.sim_backend == "gpu" else "cpu"
        return {"obs_mode": "state", "control_mode": self.task.control_mode,
                "render_mode": "rgb_array" if self.render else None,
                "sim_backend": self.sim_backend, "render_backend": render_backend}

    @property
    def env(self) -> Any:
        if self._env is None:
            gym = _maniskill()
            try:
                self._env = gym.make(self.task.env_id, max_episode_steps=self.task.horizon, **self.env_kwargs)
            except Exception as exc:
                raise SimulatorUnavailable(f"cannot create {self.task.env_id} ({exc}); {SETUP_HINT}") from exc
        return self._env

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def scene(self) -> Scene:
        """Positions of the task's named bodies now (float64, metres)."""
        base = self.env.unwrapped
        return {key: _to_numpy(_resolve(base, path).pose.p)[0].astype(np.float64)
                for key, path in self.task.bodies.items()}

    def reset(self, seed: int) -> ResetState:
        """reset(seed=seed) on a freshly built scene: the initial observation, env state, its hash and the goal.

        A plain reset keeps PhysX's contact caches (and joint drive targets) from the previous episode, so the
        same actions from the same seed diverge at the first contact depending on what ran before. Rebuilding
        the scene (`reconfigure`) makes every rollout independent of history; `RESET_OPTIONS` is recorded in
        each episode's `reset_kwargs` so ManiSkill's replay tool resets the same way.
        """
        obs, _ = self.env.reset(seed=int(seed), options=dict(RESET_OPTIONS))
        state = _to_numpy(self.env.unwrapped.get_state())[0].astype(np.float32)
        return ResetState(obs=_to_numpy(obs)[0].astype(np.float32), env_state=state,
                          init_state_sha256=state_hash(state), goal=self.task.goal(self.scene()))

    def run_expert(self, seed: int) -> Plan:
        """Run the task's closed-loop expert for the horizon and return its actions with phases."""
        self.reset(seed)
        expert = self.task.make_expert()
        actions, labels = [], []
        for _ in range(self.task.horizon):
            action, phase = expert.act(self.scene())
            actions.append(action)
            labels.append(phase)
            self.env.step(action)
            self.steps_taken += 1
        return Plan.from_labels(np.stack(actions), labels)

    def replay(self, seed: int, actions: np.ndarray) -> Rollout:
        """Replay an open-loop action sequence from reset(seed) and record everything per step."""
        actions = np.asarray(actions, dtype=np.float32)
        expected = (self.task.horizon, self.task.action_dim)
        if actions.shape != expected:
            raise AuditError(f"{self.task.env_id}: actions have shape {actions.shape}, expected {expected}")
        start = self.reset(seed)
        obs, states, success, terminated, truncated = [start.obs], [self._state_dict()], [], [], []
        predicates: dict[str, list[bool]] = {name: [] for name in self._predicate_names()}
        for action in actions:
            o, _, term, trunc, info = self.env.step(action)
            self.steps_taken += 1
            obs.append(_to_numpy(o)[0].astype(np.float32))
            states.append(self._state_dict())
            success.append(_flag(info["success"]))
            terminated.append(_flag(term))
            truncated.append(_flag(trunc))
            self._record_predicates(info, predicates)
        return Rollout(
            seed=int(seed), actions=actions, obs=np.stack(obs),
            env_states={k: np.stack([s[k] for s in states]) for k in states[0]},
            success=np.array(success, dtype=bool), terminated=np.array(terminated, dtype=bool),
            truncated=np.array(truncated, dtype=bool),
            predicates={k: np.array(v, dtype=bool) for k, v in predicates.items()},
            init_state_sha256=start.init_state_sha256, goal=start.goal,
        )

    def frames(self, seed: int, actions: np.ndarray, at: Sequence[int] | None = None) -> tuple[np.ndarray, bool]:
        """Replay from reset(seed), rendering RGB frames after the steps in `at` (0 = the initial state; default:
        every step); returns (frames [K, H, W, 3] uint8, final success). Needs `render=True`."""
        if not self.render:
            raise AuditError("this simulator was created without rendering (Simulator(..., render=True))")
        actions = np.asarray(actions, dtype=np.float32)
        wanted = set(range(len(actions) + 1) if at is None else at)
        self.reset(seed)
        frames, success = [self._frame()] if 0 in wanted else [], False
        for t, action in enumerate(actions, start=1):
            _, _, _, _, info = self.env.step(action)
            self.steps_taken += 1
            success = _flag(info["success"])
            if t in wanted:
                frames.append(self._frame())
        return np.stack(frames), success

    def _frame(self) -> np.ndarray:
        return _to_numpy(self.env.render())[0].astype(np.uint8)

    def _state_dict(self) -> dict[str, np.ndarray]:
        return _flatten_state_dict(self.env.unwrapped.get_state_dict())

    def _predicate_names(self) -> list[str]:
        return [*self.task.predicates, *(self.task.derived_predicates or {})]

    def _record_predicates(self, info: dict, predicates: dict[str, list[bool]]) -> None:
        for name in self.task.predicates:
            predicates[name].append(_flag(info[name]))
        if self.task.derived_predicates:
            scene = self.scene()
            for name, fn in self.task.derived_predicates.items():
                predicates[name].append(bool(fn(scene)))
