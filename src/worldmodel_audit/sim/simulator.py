"""The simulator adapter: the only module that imports ManiSkill/SAPIEN.

Labels always come from a full replay from `reset(seed)` on a rebuilt scene: seeded resets and replays are bitwise
deterministic on one machine, while restoring a mid-trajectory state is not exact. Given a recorded start, a
replay reaches it after the reset (`sim.start`), so that another machine's 1-ulp reset lands on the same start.
"""

from __future__ import annotations

import gc
import os
import tempfile
from collections.abc import Sequence
from dataclasses import replace
from functools import cache
from typing import Any

import numpy as np

from worldmodel_audit.core.defaults import OBS_MODES, SIM_BACKENDS
from worldmodel_audit.core.errors import AuditError, SimulatorUnavailable
from worldmodel_audit.sim import start as starts_
from worldmodel_audit.sim.arrays import attr_path, flags, flatten_state_dict, named_leaves, to_numpy
from worldmodel_audit.sim.records import ResetState, StartImages, Trace, state_hash
from worldmodel_audit.sim.rollout import Rollout
from worldmodel_audit.sim.start import RecordedStart
from worldmodel_audit.sim.step_converter import StepConverter
from worldmodel_audit.tasks.base import Scene, Task
from worldmodel_audit.tasks.plan import Plan

RESET_OPTIONS = {"reconfigure": True}
GC_EVERY_RECONFIGURES = 32
SETUP_HINT = "run `make setup` (installs Mesa >= 24 lavapipe from bookworm-backports and ManiSkill)"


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


def require_backend(backend: str) -> None:
    """Refuse GPU physics where CUDA is missing, with the reason (labels from GPU physics need GPU physics)."""
    if backend != "gpu":
        return
    import torch

    if not torch.cuda.is_available():
        raise SimulatorUnavailable(
            "GPU physics needs an NVIDIA GPU with CUDA (torch.cuda.is_available() is False here); a set whose "
            "labels came from GPU physics is only replayed on GPU physics, because CPU physics differs")


class Simulator:
    """One ManiSkill env for one task, created lazily; reset, run experts, replay actions.

    The CPU backend runs one env (`num_envs=1`); the GPU backend runs `num_envs` parallel envs, and every batch
    method fills them with up to `num_envs` seeds at a time. The single-seed methods are batches of one.
    """

    def __init__(self, task: Task, sim_backend: str = "cpu", render: bool = False, num_envs: int = 1,
                 obs_mode: str = "state", control_mode: str | None = None):
        self.task = task
        self.control_mode = control_mode or task.control_mode  # a converted set's mode, else the task's own
        if obs_mode != "state" and (obs_mode not in OBS_MODES or num_envs != 1):
            raise AuditError(f"obs_mode {obs_mode!r}: choose state, or one of {', '.join(OBS_MODES)} with one env")
        self.obs_mode = obs_mode  # rgb / rgbd: an env for the start images only (`start_images`)
        self.sim_backend = resolve_sim_backend(sim_backend)
        require_backend(self.sim_backend)
        if num_envs < 1 or (self.sim_backend == "cpu" and num_envs != 1):
            raise AuditError(f"num_envs={num_envs}: the CPU physics backend runs one env per process (parallelise "
                             "with --workers); only the gpu backend runs several envs in one process")
        self.num_envs = int(num_envs)
        self.render = render
        self._env: Any = None
        self.steps_taken = 0

    @property
    def env_kwargs(self) -> dict[str, Any]:
        """The gym.make keyword arguments, as ManiSkill's trajectory JSON records them."""
        render_backend = "gpu" if self.sim_backend == "gpu" else "cpu"
        kwargs = {"obs_mode": self.obs_mode, "control_mode": self.control_mode,
                  "render_mode": "rgb_array" if self.render else None,
                  "sim_backend": self.sim_backend, "render_backend": render_backend}
        return kwargs if self.sim_backend == "cpu" else {**kwargs, "num_envs": self.num_envs}

    @property
    def env(self) -> Any:
        if self._env is None:
            gym = _maniskill()
            try:
                self._env = gym.make(self.task.env_id, max_episode_steps=self.task.horizon, **self.env_kwargs,
                                     **self._render_kwargs())
            except Exception as exc:
                raise SimulatorUnavailable(f"cannot create {self.task.env_id} ({exc}); {SETUP_HINT}") from exc
        return self._env

    def _render_kwargs(self) -> dict[str, Any]:
        """The task's render camera (rendering only: it changes no physics, and no trajectory records it)."""
        if not self.render or self.task.render_camera is None:
            return {}
        from mani_skill.utils.sapien_utils import look_at

        eye, target = self.task.render_camera
        return {"human_render_camera_configs": {"pose": look_at(list(eye), list(target))}}

    def close(self) -> None:
        if self._env is not None:
            self._env.close()
            self._env = None

    def __enter__(self) -> Simulator:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def observation_layout(self) -> list[tuple[str, int, int]]:
        """(name, start, stop) of each part of the flat state observation after reset: ManiSkill flattens its
        state_dict observation (agent, then extra) in order, so these are the slices of `Batch.obs0`."""
        self.reset(0)
        base = self.env.unwrapped
        layout, start = [], 0
        for name, value in named_leaves(base._get_obs_state_dict(base.get_info())):
            width = int(np.prod(tuple(value.shape)[1:])) if len(value.shape) > 1 else 1
            layout.append((name, start, start + width))
            start += width
        return layout

    def scene(self, index: int = 0) -> Scene:
        """Positions of the task's named bodies in env `index` now (float64, metres)."""
        return self._scenes(index + 1)[index]

    def _scenes(self, n: int) -> list[Scene]:
        """The scenes of the first `n` envs, one device-to-host copy per body."""
        base = self.env.unwrapped
        poses = {key: to_numpy(attr_path(base, path).pose.p).astype(np.float64)
                 for key, path in self.task.bodies.items()}
        return [{key: p[i] for key, p in poses.items()} for i in range(n)]

    def reset(self, seed: int, start: RecordedStart | None = None) -> ResetState:
        """reset(seed=seed) on a freshly built scene, then (given one) the recorded start reached: the initial
        observation, env state, its hash and the goal.

        A plain reset keeps PhysX's contact caches (and joint drive targets) from the previous episode, so the
        same actions from the same seed diverge at the first contact depending on what ran before. Rebuilding
        the scene (`reconfigure`) makes every rollout independent of history; `RESET_OPTIONS` is recorded in
        each episode's `reset_kwargs` so ManiSkill's replay tool resets the same way. (GPU: see `_start`.)
        """
        return self._start([seed], [start])[0]

    def _start(self, seeds: Sequence[int], starts: Sequence[RecordedStart | None] | None = None) -> list[ResetState]:
        """Put env i in the state of reset(seed=seeds[i]), then at `starts[i]` where one is given and the reset
        landed within `START_ATOL` of it; envs past len(seeds) repeat the last seed.

        CPU: a reconfiguring reset of its one env, as `reset` describes. GPU: a partial reset per env with its own
        seed (rebuilding the GPU scene would cost far more than the replay), so an env's start depends on its
        seed only, not on which seeds share the batch.
        """
        obs, reached = self._reset_and_reach(seeds, starts)
        obs = to_numpy(obs).astype(np.float32)
        states = to_numpy(self.env.unwrapped.get_state()).astype(np.float32)
        return [ResetState(obs=obs[i], env_state=states[i], init_state_sha256=state_hash(states[i]),
                           goal=self.task.goal(scene), start=reached[i][0], start_delta=reached[i][1])
                for i, scene in enumerate(self._scenes(len(seeds)))]

    def _reset_and_reach(self, seeds: Sequence[int], starts: Sequence[RecordedStart | None] | None
                         ) -> tuple[Any, list[tuple[str, float | None]]]:
        """The resets `_start` describes; (the observation of every env, (kind, max |Δ|) per given start)."""
        env = self.env
        padded = [int(s) for s in seeds] + [int(seeds[-1])] * (self.num_envs - len(seeds))
        if self.sim_backend == "cpu":
            obs, _ = env.reset(seed=padded[0], options=dict(RESET_OPTIONS))
        else:
            import torch

            for i, seed in enumerate(padded):
                obs, _ = env.reset(seed=seed, options={"env_idx": torch.tensor([i], device=env.unwrapped.device)})
        reached = self._reach(list(starts) if starts is not None else [None] * len(seeds))
        if any(kind == starts_.RESTORED for kind, _ in reached):
            obs = env.unwrapped.get_obs()  # observed again at the restored start
        return obs, reached

    def _reach(self, starts: Sequence[RecordedStart | None]) -> list[tuple[str, float | None]]:
        """Compare each env's reset state with its recorded start and set the differing entries where the reset
        is within `START_ATOL`; (kind, max |Δ|) per env (`sim.start`)."""
        base = self.env.unwrapped
        current = flatten_state_dict(base.get_state_dict())
        out: list[tuple[str, float | None]] = []
        restore: dict[int, dict[str, np.ndarray]] = {}
        for i, start in enumerate(starts):
            if start is None:
                out.append((starts_.FROM_RESET, None))
                continue
            now = {k: v[i] for k, v in current.items()}
            delta = starts_.state_delta(now, start.state)
            kind = starts_.start_kind(delta)
            if kind == starts_.RESTORED:
                restore[i] = {k: np.asarray(v, np.float32) for k, v in start.state.items()
                              if not np.array_equal(now[k], v)}
            out.append((kind, delta))
        if restore:
            self._set_entries(current, restore)
        return out

    def _set_entries(self, current: dict[str, np.ndarray], restore: dict[int, dict[str, np.ndarray]]) -> None:
        """Set env i's entries to `restore[i]` (the other envs keep theirs). An articulation whose root is unchanged
        gets only its joint positions and velocities: setting its root pose moves it by ~1e-8 here."""
        import torch

        base = self.env.unwrapped
        keys = dict.fromkeys(k for entries in restore.values() for k in entries)
        rows = {k: current[k].copy() for k in keys}
        for i, entries in restore.items():
            for k, v in entries.items():
                rows[k][i] = v
        controller: dict[str, np.ndarray] = {}
        for key, value in rows.items():
            kind, name = key.split("/", 1)
            if kind == "actors":
                base.scene.actors[name].set_state(torch.from_numpy(value))
            elif kind == "articulations":
                self._set_articulation(base.scene.articulations[name], current[key], value, torch)
            elif kind == "controller":
                controller[name] = value
            else:
                raise AuditError(f"cannot restore state entry {key!r} of {self.task.env_id}")
        if any(k.startswith("articulations/") for k in rows):
            self._reset_controllers(list(restore))  # their start and targets come from the joints set
        if controller:
            state = base.agent.get_controller_state()
            for name, value in controller.items():
                *path, leaf = name.split("/")
                node = state
                for part in path:
                    node = node[part]
                node[leaf] = torch.from_numpy(value)
            base.agent.set_controller_state(state)
        if base.gpu_sim_enabled:
            base.scene._gpu_apply_all()
            base.scene.px.gpu_update_articulation_kinematics()
            base.scene._gpu_fetch_all()

    def _reset_controllers(self, envs: list[int]) -> None:
        """Reset the controllers of `envs` as reset(seed) did, now from the restored joint positions (the recording
        machine's reset derived them from those)."""
        scene = self.env.unwrapped.scene
        mask = scene._reset_mask.clone()
        scene._reset_mask[:] = False
        scene._reset_mask[envs] = True
        try:
            self.env.unwrapped.agent.controller.reset()
        finally:
            scene._reset_mask = mask

    @staticmethod
    def _set_articulation(art: Any, before: np.ndarray, value: np.ndarray, torch: Any) -> None:
        if not np.array_equal(before[:, :13], value[:, :13]):
            art.set_state(torch.from_numpy(value))
            return
        dof = (value.shape[1] - 13) // 2
        art.set_qpos(torch.from_numpy(np.ascontiguousarray(value[:, 13:13 + dof])))
        art.set_qvel(torch.from_numpy(np.ascontiguousarray(value[:, 13 + dof:])))

    def perturbable(self) -> dict[str, slice]:
        """The start entries another machine's reset could move by an ulp: poses (position, orientation) of the
        non-static bodies and the robots' joint positions, as slices of each state-dict entry."""
        base = self.env.unwrapped
        out: dict[str, slice] = {}
        for key, value in flatten_state_dict(base.get_state_dict()).items():
            kind, name = key.split("/", 1)
            if kind == "actors" and base.scene.actors[name].px_body_type != "static":
                out[key] = slice(0, 7)
            elif kind == "articulations":
                out[key] = slice(13, 13 + (value.shape[1] - 13) // 2)
        return out

    def start_images(self, seed: int, start: RecordedStart | None = None) -> StartImages:
        """reset(seed) on a rebuilt scene (the recorded start reached, as `reset` does), and the sensor cameras'
        images of that start (needs obs_mode rgb or rgbd: ManiSkill's default sensor cameras of the task, at their
        default resolution)."""
        if self.obs_mode == "state":
            raise AuditError("this simulator observes state only (Simulator(..., obs_mode='rgb') renders images)")
        obs, _ = self._reset_and_reach([seed], [start])
        state = to_numpy(self.env.unwrapped.get_state()).astype(np.float32)[0]
        sensors = obs["sensor_data"]
        cameras = tuple(sensors)
        rgb = np.stack([to_numpy(sensors[c]["rgb"])[0] for c in cameras]).astype(np.uint8)
        depth = np.stack([to_numpy(sensors[c]["depth"])[0] for c in cameras]).astype(np.int16) \
            if self.obs_mode == "rgbd" else None
        return StartImages(cameras, rgb, depth, state_hash(state), self.task.goal(self.scene()))

    def _chunks(self, n: int) -> list[slice]:
        return [slice(lo, min(lo + self.num_envs, n)) for lo in range(0, n, self.num_envs)]

    def _step(self, actions: np.ndarray) -> tuple[Any, Any, Any, Any, dict]:
        """Step every env; `actions` has one row per env in use, the remaining envs get zero actions."""
        n = len(actions)
        self.steps_taken += n
        if self.num_envs == 1:
            return self.env.step(actions[0])
        batch = np.zeros((self.num_envs, actions.shape[1]), np.float32)
        batch[:n] = actions
        return self.env.step(batch)

    def advance(self, actions: np.ndarray) -> tuple[np.ndarray, bool, float]:
        """Step the one env of an episode begun with `reset` by each action of `actions` [K, A] (no reset): the
        state observation reached (the layout of `Batch.obs0`), success and the task's reward after the last step
        (ManiSkill's default `normalized_dense` reward: 1 where the task succeeds)."""
        if self.num_envs != 1:
            raise AuditError("stepping an episode runs one env (the CPU backend)")
        obs, success, reward = None, False, 0.0
        for action in np.asarray(actions, np.float32).reshape(-1, self.action_dim):
            o, r, _, _, info = self._step(action[None])
            obs, success, reward = o, flags(info["success"], 1)[0], float(to_numpy(r).reshape(-1)[0])
        if obs is None:
            raise AuditError("advance needs at least one action")
        return to_numpy(obs).astype(np.float32).reshape(-1), success, reward

    def run_expert(self, seed: int) -> Plan:
        """Run the task's closed-loop expert for the horizon and return its actions with phases."""
        return self.run_experts([seed])[0]

    def run_experts(self, seeds: Sequence[int]) -> list[Plan]:
        """Run one closed-loop expert per seed, `num_envs` seeds at a time."""
        plans: list[Plan] = []
        for chunk in self._chunks(len(seeds)):
            batch = list(seeds[chunk])
            self._start(batch)
            experts = [self.task.make_expert() for _ in batch]
            actions: list[list[np.ndarray]] = [[] for _ in batch]
            labels: list[list[str]] = [[] for _ in batch]
            for _ in range(self.task.horizon):
                for i, scene in enumerate(self._scenes(len(batch))):
                    action, phase = experts[i].act(scene)
                    actions[i].append(action)
                    labels[i].append(phase)
                self._step(np.stack([a[-1] for a in actions]))
            plans += [Plan.from_labels(np.stack(a), p) for a, p in zip(actions, labels, strict=True)]
        return plans

    def replay(self, seed: int, actions: np.ndarray, start: RecordedStart | None = None) -> Rollout:
        """Replay an open-loop action sequence from reset(seed) (and the recorded `start`, given one) and record
        everything per step."""
        return self.replay_many([seed], [actions], [start])[0]

    def replay_converted(self, seed: int, source_actions: np.ndarray, start: RecordedStart | None = None) -> Rollout:
        """Replay a plan of the task's own control mode (end-effector deltas) from reset(seed) in this simulator's
        mode, each step converted from the state it reached; the rollout's actions are the converted ones."""
        if self.num_envs != 1:
            raise AuditError("converting control modes replays one env at a time (the CPU backend)")
        source = np.asarray(source_actions, dtype=np.float32)
        expected = (self.task.horizon, self.task.action_dim)
        if source.shape != expected:
            raise AuditError(f"{self.task.env_id}: {self.task.control_mode} actions have shape {source.shape}, "
                             f"expected {expected}")
        return self._replay_batch([seed], [source], [start], convert=True)[0]

    @property
    def action_dim(self) -> int:
        """The action width in this simulator's control mode (`Task.action_dim` in the task's own mode)."""
        if self.control_mode == self.task.control_mode:
            return self.task.action_dim
        return int(self.env.unwrapped.single_action_space.shape[-1])

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """The env's action bounds (low, high) in this simulator's control mode: what a planner may choose."""
        space = self.env.unwrapped.single_action_space
        return np.asarray(space.low, np.float32), np.asarray(space.high, np.float32)

    def replay_many(self, seeds: Sequence[int], actions: Sequence[np.ndarray],
                    starts: Sequence[RecordedStart | None] | None = None) -> list[Rollout]:
        """Replay `actions[i]` from reset(seeds[i]) (and `starts[i]`, where given) for every i, `num_envs` at a
        time; rollouts in input order."""
        if len(seeds) != len(actions) or (starts is not None and len(starts) != len(seeds)):
            raise AuditError(f"{len(seeds)} seeds but {len(actions)} action sequences"
                             + ("" if starts is None else f" and {len(starts)} starts"))
        checked = [self._checked(a) for a in actions]
        wanted = list(starts) if starts is not None else [None] * len(seeds)
        out: list[Rollout] = []
        for chunk in self._chunks(len(seeds)):
            out += self._replay_batch(list(seeds[chunk]), checked[chunk], wanted[chunk])
        return out

    def _checked(self, actions: np.ndarray) -> np.ndarray:
        actions = np.asarray(actions, dtype=np.float32)
        expected = (self.task.horizon, self.action_dim)
        if actions.shape != expected:
            raise AuditError(f"{self.task.env_id}: actions have shape {actions.shape}, expected {expected} "
                             f"({self.control_mode})")
        return actions

    def _replay_batch(self, seeds: list[int], actions: list[np.ndarray], starts: list[RecordedStart | None],
                      convert: bool = False) -> list[Rollout]:
        n = len(seeds)
        trace = Trace(self._start(seeds, starts), self._predicate_names())
        trace.add_states(self._state_dicts())
        stacked = np.stack(actions)
        if convert:
            stacked, source = np.zeros((1, self.task.horizon, self.action_dim), np.float32), stacked
            to_mode = StepConverter(self.env, self.task.control_mode)
        for t in range(self.task.horizon):
            if convert:
                stacked[0, t] = to_mode(source[0, t])
            o, _, term, trunc, info = self._step(stacked[:, t])
            obs = to_numpy(o).astype(np.float32)
            for i in range(n):
                trace.obs[i].append(obs[i])
            trace.add_states(self._state_dicts())
            trace.add_flags("success", flags(info["success"], n))
            trace.add_flags("terminated", flags(term, n))
            trace.add_flags("truncated", flags(trunc, n))
            self._record_predicates(info, trace, n)
        if convert:
            return [replace(trace.rollout(0, seeds[0], stacked[0]), source_actions=source[0])]
        return [trace.rollout(i, seed, actions[i]) for i, seed in enumerate(seeds)]

    def frames(self, seed: int, actions: np.ndarray, at: Sequence[int] | None = None,
               start: RecordedStart | None = None) -> tuple[np.ndarray, bool]:
        """Replay from reset(seed) (and the recorded `start`), rendering RGB frames after the steps in `at` (0 = the
        initial state; default: every step); returns (frames [K, H, W, 3] uint8, final success). Needs
        `render=True`."""
        if not self.render:
            raise AuditError("this simulator was created without rendering (Simulator(..., render=True))")
        actions = np.asarray(actions, dtype=np.float32)
        wanted = set(range(len(actions) + 1) if at is None else at)
        self.reset(seed, start)
        frames, success = [self._frame()] if 0 in wanted else [], False
        for t, action in enumerate(actions, start=1):
            _, _, _, _, info = self._step(action[None])
            success = flags(info["success"], 1)[0]
            if t in wanted:
                frames.append(self._frame())
        return np.stack(frames), success

    def _frame(self) -> np.ndarray:
        return to_numpy(self.env.render())[0].astype(np.uint8)

    def _state_dicts(self) -> dict[str, np.ndarray]:
        return flatten_state_dict(self.env.unwrapped.get_state_dict())

    def _predicate_names(self) -> list[str]:
        return [*self.task.predicates, *(self.task.derived_predicates or {})]

    def _record_predicates(self, info: dict, trace: Trace, n: int) -> None:
        for name in self.task.predicates:
            trace.add_flags(name, flags(info[name], n))
        if self.task.derived_predicates:
            scenes = self._scenes(n)
            for name, fn in self.task.derived_predicates.items():
                trace.add_flags(name, [bool(fn(scene)) for scene in scenes])
