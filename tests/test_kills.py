"""SIGKILL at seeded points of a real build (shard writes, the config, assembly, the final swap, random moments):
every resume ends at the uninterrupted build's content hash with no temp folder left. And an xdist search killed
while it writes the corpus leaves only complete counterexample files.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_server import CliServer
from conftest import REPO, requires_sim, stamped, wmaudit

from worldmodel_audit.core.defaults import CACHE_DIR
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.store import corpus

pytestmark = [requires_sim, pytest.mark.sim, pytest.mark.slow]
TINY = ("--bases-per-task", "1", "--fragility-draws", "0")  # kill points are renames and writes, not replays
POINTS = 20
SEED = 20261215
BUILD_LIMIT_S = 900  # a bound on a hang only; a tiny build takes seconds

# Each build below is a child of the tests' CLI fork server (`cli_server`): the CLI's own `main` in a process of its
# own, with a prelude that SIGKILLs it at the N-th event of a kind: an atomic rename (a shard, the build config or
# the final swap: the temp file is complete, not yet in place), or the opening of an HDF5 file during assembly; or
# killed N tenths of a second after the fork. Only the 5-6 s of interpreter, torch and ManiSkill start-up is paid
# once instead of once per kill point. The uninterrupted build and the final resume are fresh interpreters.
ARM = """
import os, signal
import h5py
def arm(kind, n):
    count = [0]
    def tick():
        count[0] += 1
        if count[0] == n:
            os.kill(os.getpid(), signal.SIGKILL)
    if kind == "replace":
        real = os.replace
        def replace(*a, **k):
            tick()
            return real(*a, **k)
        os.replace = replace
    elif kind == "h5":
        real_file = h5py.File
        class File(real_file):
            def __init__(self, name, mode="r", *a, **k):
                if mode == "w":
                    tick()
                super().__init__(name, mode, *a, **k)
        h5py.File = File
arm({kind!r}, {n})
"""


def kill_points() -> list[tuple[str, int]]:
    """20 seeded points: renames and HDF5 writes at varying counts, and a few wall-clock moments."""
    rng = random.Random(SEED)
    points = [("replace", rng.randint(1, 4)) for _ in range(10)] + [("h5", rng.randint(1, 3)) for _ in range(6)]
    points += [("time", rng.randint(20, 60)) for _ in range(4)]  # tenths of a second after the start
    rng.shuffle(points)
    return points


def run_killed(server: CliServer, kind: str, n: int, out: Path) -> int:
    """One build of `out` in a child of the fork server, killed at (kind, n); its exit code (-9: killed)."""
    prelude = "" if kind == "time" else ARM.format(kind=kind, n=n)
    pid = server.start(["build", *TINY, "--out", str(out)], prelude=prelude)
    if kind == "time":
        time.sleep(n / 10)
        os.kill(pid, signal.SIGKILL)
    try:
        return server.wait(pid, BUILD_LIMIT_S)
    except subprocess.TimeoutExpired:
        pytest.fail(f"{kind}@{n}: no exit code in {BUILD_LIMIT_S} s (a forked build that hangs)")


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> str:
    out = tmp_path_factory.mktemp("whole") / "set"
    assert wmaudit("build", *TINY, "--out", str(out), fresh=True).returncode == 0
    return fmt.load(out).content_hash


def test_builds_killed_at_twenty_points_resume_to_the_same_hash(uninterrupted: str, tmp_path: Path) -> None:
    out = tmp_path / "set"
    kills = 0
    server = CliServer({**os.environ, "PYTHONWARNINGS": "ignore"})
    for kind, n in kill_points():
        rc = run_killed(server, kind, n, out)
        kills += rc == -signal.SIGKILL
        if rc == 0:  # this run got to the end before its kill point: start the chain over from nothing
            assert fmt.load(out).content_hash == uninterrupted
            for leftover in (out, out.with_name("set.partial")):
                subprocess.run(["rm", "-rf", str(leftover)], check=True)
            continue
        assert rc == -signal.SIGKILL, f"{kind}@{n} exited {rc}"
        if out.exists():
            assert fmt.load(out).content_hash == uninterrupted  # a reader never sees a torn set
    server.close()
    assert kills >= POINTS // 2
    resumed = wmaudit("build", *TINY, "--out", str(out), fresh=True)
    assert resumed.returncode == 0, resumed.stderr[-2000:]
    assert fmt.load(out).content_hash == uninterrupted
    assert not out.with_name("set.partial").exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no stray temp folder or file


def test_a_killed_xdist_search_leaves_only_complete_counterexamples(tmp_path: Path) -> None:
    toys = REPO / "tests" / "toy_models.py"
    store = tmp_path / "corpus"
    stamped(tmp_path / CACHE_DIR)  # the run's cache folder (in its working directory) holds the shipped set's stamp
    proc = subprocess.Popen([sys.executable, "-m", "pytest", f"--world-model={toys}:planted", "--audit-search",
                             "--audit-search-budget=6", f"--audit-corpus={store}", "-n", "2", "-p", "no:cacheprovider",
                             "-q", "-k", "search and open-lift"], cwd=tmp_path, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    while not list(store.glob("*/*.json")) and proc.poll() is None:  # in the model's folder; bounded by the run's end
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the controller and both workers, mid-write
    proc.wait()
    saved = corpus.load_all(store)  # every file that is there parses
    assert saved, "the search wrote no counterexample before it was killed"
    assert all(cx.operator == "open-lift" for cx in saved)
