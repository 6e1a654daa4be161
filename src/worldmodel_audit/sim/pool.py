"""The per-process simulator pool: one env per (task, backend, batch size, rendering, obs mode), created on first
use.

Creating an env costs seconds (the ManiSkill import, a scene build), so every stage that replays in a worker
process asks this pool instead of keeping a cache of its own.
"""

from __future__ import annotations

from worldmodel_audit.core.defaults import GPU_ENVS
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.sim.simulator import Simulator, require_backend
from worldmodel_audit.tasks import get_task

_SIMULATORS: dict[tuple[str, str, int, bool, str, str | None], Simulator] = {}


def simulator_for(env_id: str, backend: str = "cpu", num_envs: int = 1, render: bool = False,
                  obs_mode: str = "state", control_mode: str | None = None) -> Simulator:
    """This process's simulator for (task, backend, num_envs, render, obs_mode, control mode: None for the task's
    own), created on first use.

    A GPU simulator holds device memory for all its envs, so a process keeps one: asking for another closes it.
    """
    key = (env_id, backend, num_envs, render, obs_mode, control_mode)
    if key not in _SIMULATORS:
        if backend == "gpu":
            for old in [k for k in _SIMULATORS if k[1] == "gpu"]:
                _SIMULATORS.pop(old).close()
        _SIMULATORS[key] = Simulator(get_task(env_id), sim_backend=backend, num_envs=num_envs, render=render,
                                     obs_mode=obs_mode, control_mode=control_mode)
    return _SIMULATORS[key]


def batch_size(backend: str, num_envs: int | None = None) -> int:
    """Envs per simulator: 1 on the CPU backend; on the GPU backend `num_envs` (default `defaults.GPU_ENVS`).
    Checks here, before any work starts, that the backend can run on this machine."""
    require_backend(backend)
    if backend != "gpu":
        if num_envs not in (None, 1):
            raise AuditError(f"--num-envs {num_envs}: the CPU physics backend runs one env per process; "
                             "parallelise with --workers, or use --sim-backend gpu")
        return 1
    if num_envs is not None and num_envs < 1:
        raise AuditError("--num-envs must be at least 1")
    return GPU_ENVS if num_envs is None else int(num_envs)
