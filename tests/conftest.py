"""Shared fixtures: synthetic rollouts and audit sets (no simulator), and a tiny simulator-built set."""

from __future__ import annotations

import atexit
import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_server import CliServer

from worldmodel_audit.core.defaults import CACHE_DIR, KEY_ENV
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import stamps, writing
from worldmodel_audit.sim.rollout import Rollout

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True, scope="session")
def _own_cache_key(tmp_path_factory: pytest.TempPathFactory) -> None:
    """The cache key of this test session (and its subprocesses): never the user's own under ~/.config. Under xdist
    the workers share one, in the session's base folder (their own folders are in it), so a stamp or a cached score
    one worker writes in a shared cache folder (`.wmaudit/cache` of the working directory) is read by the other, as
    in a serial run, instead of each re-verifying and re-sealing over the other's."""
    if os.environ.get("PYTEST_XDIST_WORKER"):
        os.environ[KEY_ENV] = str(tmp_path_factory.getbasetemp().parent / "cache-key")
    else:
        os.environ[KEY_ENV] = str(tmp_path_factory.mktemp("key") / "cache-key")


def session_env(env: dict[str, str]) -> dict[str, str]:
    """`env` (a module's copy of the environment, taken when it was imported, before `_own_cache_key` ran) with this
    session's cache key: a subprocess given it seals and reads with the session's key, never the user's own."""
    return {**env, KEY_ENV: os.environ[KEY_ENV]}


_STAMPS: list[Path] = []  # this session's folder for the shipped set's verification stamp (one per xdist worker)


@pytest.fixture(autouse=True, scope="session")
def _stamp_folder(_own_cache_key: None, tmp_path_factory: pytest.TempPathFactory) -> None:
    _STAMPS[:] = [tmp_path_factory.mktemp("stamps")]


def stamped(cache: Path) -> Path:
    """`cache` (a cache folder, made if need be) holding this session's verification stamp of the shipped set, so a
    run that uses it loads the set as an unchanged one: the set's data hashes are checked in full once per session
    (and xdist worker), not once per run. The stamp is sealed with this session's key (`_own_cache_key`), which the
    subprocesses share; only the stamp is shared, never cached scores. For tests whose subject is not verification."""
    source = _STAMPS[0]
    if not (source / stamps.STAMP_DIR).is_dir():
        fmt.load(fmt.REFERENCE_SET, stamp_cache=source)  # every trajectory hashed, and the stamp written
    (cache / stamps.STAMP_DIR).mkdir(parents=True, exist_ok=True)
    for stamp in (source / stamps.STAMP_DIR).glob("*.json"):
        shutil.copyfile(stamp, cache / stamps.STAMP_DIR / stamp.name)
    return cache


@pytest.fixture(autouse=True)
def _stamped_pytester(request: pytest.FixtureRequest) -> None:
    """A `pytester` run's default cache folder (`.wmaudit/cache` in its folder) holds the shipped set's stamp."""
    if "pytester" in request.fixturenames:
        stamped(request.getfixturevalue("pytester").path / CACHE_DIR)


def make_rollout(seed: int = 0, success: bool = True, digest: str = "a" * 64, goal=(0.1, 0.2, 0.3),
                 horizon: int = 5, value: float = 0.0) -> Rollout:
    """A small synthetic rollout whose final success is `success`."""
    succ = np.zeros(horizon, dtype=bool)
    succ[-1] = success
    return Rollout(seed=seed, actions=np.full((horizon, 4), value, np.float32),
                   obs=np.arange((horizon + 1) * 3, dtype=np.float32).reshape(horizon + 1, 3) + value,
                   env_states={"actors/cube": np.ones((horizon + 1, 13), np.float32) * value},
                   success=succ, terminated=succ.copy(), truncated=np.zeros(horizon, bool),
                   predicates={"is_grasped": succ.copy()}, init_state_sha256=digest,
                   goal=np.asarray(goal, np.float32))


def synthetic_set(out: Path, units: int = 3, negatives: int = 2, backend: str = "cpu",
                  splits: tuple[str, ...] = ("train", "val", "test"), mining: dict | None = None,
                  env_id: str = "Fake-v1") -> Path:
    """Write a small, valid audit set with one task of synthetic trajectories, labelled on `backend` physics; unit
    u in `splits[u % len(splits)]`, and `mining` recorded in the manifest as a mined set's run."""
    items = []
    for u in range(units):
        split = splits[u % len(splits)]
        uid = f"{env_id}-seed{u:04d}"
        base = {"episode_seed": u, "control_mode": "pd_ee_delta_pos", "elapsed_steps": 5,
                "reset_kwargs": {"seed": u, "options": None}, "unit_id": uid, "split": split,
                "init_state_sha256": f"{u:064d}", "goal": [0.1, 0.2, 0.3], "phases": None}
        items.append(({**base, "episode_id": len(items), "success": True, "role": "positive", "operator": None,
                       "family": None, "params": {}}, fmt.rollout_arrays(make_rollout(u, True, value=u))))
        for k in range(negatives):
            items.append(({**base, "episode_id": len(items), "success": False, "role": "negative",
                           "operator": f"op{k}", "family": "contact", "params": {"x": k + 1}},
                          fmt.rollout_arrays(make_rollout(u, False, value=u + 0.5 * k))))
    doc = writing.trajectory_json(env_id, {"obs_mode": "state"}, 5, [])
    manifest = {"complete": True, "build": {"sim_backend": backend}, "versions": {},
                "counts": {"bases": units, "negatives": units * negatives, "random_failures": 0},
                **({"mining": mining} if mining is not None else {})}
    return writing.write(out, manifest, {env_id: (doc, items)})


@pytest.fixture
def fake_set(tmp_path: Path) -> Path:
    return synthetic_set(tmp_path / "set")


def wmaudit(*args: str, timeout: float | None = None, fresh: bool = False, **kw) -> subprocess.CompletedProcess:
    """Run the CLI in a process of its own, as a user would (no time limit: tests bound the work, not the wall
    time): a child of this test process's CLI fork server (`cli_server`), or with `fresh` a new interpreter."""
    env = {**os.environ, "PYTHONWARNINGS": "ignore", **kw.pop("env", {})}
    if not fresh:
        return _cli_server().run(args, timeout=timeout, env=env, **kw)
    return subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env, **kw)


@functools.cache
def _cli_server() -> CliServer:
    server = CliServer({**os.environ, "PYTHONWARNINGS": "ignore"})
    atexit.register(server.close)
    return server


def simulator_available() -> bool:
    try:
        from worldmodel_audit.sim.simulator import _maniskill

        _maniskill()
    except Exception:
        return False
    return True


requires_sim = pytest.mark.skipif(not simulator_available(), reason="ManiSkill/SAPIEN unavailable here")
