"""Writers of sets never lose each other's work: a second writer of an output is refused while the first holds it,
two merges into one set at once keep every unit either reports, a writer killed between the swap's two renames
leaves a set the next run restores, temp files of a killed `add-observations` are removed, and a full disk during a
merge is one line with the set as it was. Replays run on the stand-in simulator (`hostile.fake_replay`), in-process
or in `fault_driver.py` subprocesses; merges write into `hostile.merge_set` (the shipped set cut down to three units),
so each rewrite of the set is of a few hundred kB, not of the shipped set's 25 MB.
"""

from __future__ import annotations

import fcntl
import os
import subprocess
import sys
import time
from pathlib import Path

import hostile
import pytest
from conftest import stamped

from worldmodel_audit import cli
from worldmodel_audit.dataset import add_observations as ao
from worldmodel_audit.dataset import format as fmt

DRIVER = Path(__file__).with_name("fault_driver.py")


def _env(tmp: Path) -> dict[str, str]:
    stamped(tmp / "cache")  # the shipped set's stamp: its copies are recognised by their bytes, not re-verified
    return {**os.environ, "PYTHONWARNINGS": "ignore", "WMAUDIT_CACHE_DIR": str(tmp / "cache")}


def _driver(tmp: Path, how: str, *args: str, options: tuple[str, ...] = ()) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(DRIVER), how, *options, "--", *args], cwd=tmp, env=_env(tmp),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _merge(corpus: Path, into: Path) -> list[str]:
    return ["corpus", "merge", str(corpus), "--set", str(into)]


def _found_params(root: Path) -> list[dict]:
    return sorted((b.params for b in fmt.load(root).branches if b.split == "found" and b.role == "negative"),
                  key=str)


def _hidden(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir() if p.name.startswith("."))


@pytest.mark.parametrize("command", ["merge", "build"])
def test_a_second_writer_is_refused_while_the_first_holds_the_output(command: str, tmp_path: Path, capsys,
                                                                       monkeypatch) -> None:
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(tmp_path / "cache"))
    hostile.fake_sim(monkeypatch)
    if command == "merge":
        out = hostile.merge_set(tmp_path)
        args = _merge(hostile.corpus_of(tmp_path, hostile.counterexample().to_json()), out)
    else:
        out = tmp_path / "built"
        args = ["build", "--tasks", "PushCube-v1", "--bases-per-task", "1", "--fragility-draws", "0", "--out",
                str(out)]
    with open(out.parent.resolve() / f".{out.name}.lock", "a") as held:  # another writer holds the output
        fcntl.flock(held, fcntl.LOCK_EX)
        rc = cli.main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and len(err) == 1 and "is being written by another process" in err[0], err[-3:]
    assert (command == "build" and not out.exists()) or fmt.load(out).select(split="found") == []


def _wait_for(proc: subprocess.Popen, marker: Path) -> None:
    while not marker.exists() and proc.poll() is None:  # bounded by the run's end
        time.sleep(0.05)


def test_two_merges_into_one_set_at_once_lose_no_units(tmp_path: Path) -> None:
    """Both merges load the set; the first holds it while it waits before writing, the second then tries."""
    target, sync = hostile.merge_set(tmp_path), tmp_path / "sync"
    sync.mkdir()
    first = _driver(tmp_path, "pause", *_merge(hostile.corpus_of(tmp_path, hostile.counterexample(20).to_json(),
                                                                name="a"), target), options=(str(sync),))
    _wait_for(first, sync / f"ready-{first.pid}")
    second = _driver(tmp_path, "pause", *_merge(hostile.corpus_of(tmp_path, hostile.counterexample(15).to_json(),
                                                                 name="b"), target), options=(str(sync),))
    _wait_for(second, sync / f"ready-{second.pid}")
    (sync / "go").touch()
    runs = [(steps, proc, *proc.communicate()) for steps, proc in ((20, first), (15, second))]
    assert runs[0][1].returncode == 0, runs[0][3][-2000:]
    reported = [{"open_steps": steps} for steps, proc, out, _ in runs if proc.returncode == 0 and "added 1" in out]
    assert all(p in _found_params(target) for p in reported)  # every unit a run reported as added is there
    for _, proc, _, err in runs:
        assert proc.returncode == 0 or (proc.returncode == 2 and "is being written by another process" in err)


def test_a_writer_killed_between_the_swaps_renames_leaves_a_set_the_next_run_restores(tmp_path: Path, capsys,
                                                                                       monkeypatch) -> None:
    target = hostile.merge_set(tmp_path)
    before = fmt.load(target).content_hash
    corpus = hostile.corpus_of(tmp_path, hostile.counterexample().to_json())
    killed = _driver(tmp_path, "kill-at-swap", *_merge(corpus, target))
    killed.communicate()
    assert killed.returncode == -9 and not target.exists()  # killed with the old set renamed away
    assert fmt.load(target).content_hash == before  # the next run finds it and puts it back
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(tmp_path / "cache"))
    hostile.fake_sim(monkeypatch)
    assert cli.main(_merge(corpus, target)) == 0, capsys.readouterr().err
    assert _found_params(target) == [{"open_steps": 20}]
    assert _hidden(tmp_path) == []  # no old, temp or lock folder left


def test_temp_files_of_a_killed_add_observations_are_removed(tmp_path: Path, monkeypatch) -> None:
    copy = hostile.set_copy(tmp_path)
    stale = [copy / ".PushCube-v1.obs.999999999.12.tmp.h5", copy / ".manifest.999999999.13.tmp.json"]
    for path in stale:  # what a killed run (no such process) left in the set
        path.write_bytes(b"half written")

    def stored(aset: fmt.AuditSet, wanted: dict, mode: str, *args: object) -> dict:
        return {env_id: ao._intact(aset.observations, env_id, seeds, mode) for env_id, seeds in wanted.items()}

    monkeypatch.setattr(ao, "render_starts", stored)  # a render that agrees with every stored image
    assert ao.add_observations(copy, "rgb", progress=False).rendered == 0
    assert not any(p.exists() for p in stale)


def test_a_full_disk_during_a_merge_is_one_line_and_keeps_the_set(tmp_path: Path) -> None:
    source = hostile.merge_set(tmp_path)
    before = fmt.load(source).content_hash
    corpus = hostile.corpus_of(tmp_path, hostile.counterexample().to_json())
    full = _driver(tmp_path, "max-bytes", "corpus", "merge", str(corpus), "--set", str(source), "--out",
                   str(tmp_path / "merged"), options=(str(1 << 16),))
    _, err = full.communicate()
    lines = err.strip().splitlines()
    assert full.returncode == 2 and len(lines) == 1, lines[-5:]
    assert lines[0].startswith("wmaudit corpus: error: cannot write the set") and "File too large" in lines[0]
    assert fmt.load(source).content_hash == before and not (tmp_path / "merged").exists()
    assert _hidden(tmp_path) == []  # the temp folder and the lock are gone
