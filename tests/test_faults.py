"""Fault injection: every corrupted, hostile or mistaken input gets one clear line and the right exit code, deletes
nothing, writes nothing outside its output path, and never poisons the score cache.

Each case builds its input from a small synthetic set or a copy of the shipped one; none needs the simulator.
`wmaudit` runs in-process (`cli.main`), so a case costs milliseconds, not an interpreter start.
"""

from __future__ import annotations

import hashlib
import hmac
import json
import os
import re
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path

import h5py
import hostile
import numpy as np
import pytest
import toy_models
from conftest import REPO, make_rollout, requires_sim, synthetic_set

from worldmodel_audit import cli, search
from worldmodel_audit.cli import common as cli_common
from worldmodel_audit.cli import train as cli_train
from worldmodel_audit.core.defaults import KEY_ENV
from worldmodel_audit.core.errors import AuditError
from worldmodel_audit.core.fileio import sha256_file
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.dataset import stamps
from worldmodel_audit.dataset.stamps import _stat
from worldmodel_audit.interventions import get_operator
from worldmodel_audit.models import scoring
from worldmodel_audit.models.protocol import Batch, LoadedModel
from worldmodel_audit.models.scoring import score_audit_set, score_branches
from worldmodel_audit.search.intervention import Intervention
from worldmodel_audit.search.outcome import Evaluation
from worldmodel_audit.sim.start import DIFFERS
from worldmodel_audit.store import corpus

pytest_plugins = ["pytester"]
TOYS = str(REPO / "tests" / "toy_models.py")
REF = fmt.load(fmt.REFERENCE_SET)


@dataclass(frozen=True)
class Case:
    """`make(tmp)` returns the wmaudit arguments; the run must exit `rc` with one stderr line matching `message`
    (no stderr line at all where `message` is empty), delete nothing `kept` checks, leave the package data as it
    was, and never run code from a file (the marker file `<tmp>/MARKER` stays unwritten)."""

    name: str
    make: Callable[[Path], list[str]]
    rc: int
    message: str
    kept: Callable[[Path], bool] = lambda tmp: True  # what must still be there afterwards
    sim: bool = False  # replays go to the stand-in simulator (`hostile.fake_sim`)
    process: bool = False  # run `wmaudit` in its own process (for code that ends the process it runs in)


def _keepsake(tmp: Path) -> Path:
    folder = tmp / "precious"
    folder.mkdir()
    (folder / "thesis.tex").write_text("do not delete")
    return folder


def _kept(tmp: Path) -> bool:
    return (tmp / "precious" / "thesis.tex").read_text() == "do not delete"


def _set_copy(tmp: Path, name: str = "copy") -> Path:
    return Path(shutil.copytree(fmt.REFERENCE_SET, tmp / name))


def _edit_json(path: Path, edit: Callable[[dict], None]) -> None:
    doc = json.loads(path.read_text())
    edit(doc)
    path.write_text(json.dumps(doc))


def _flip_actions(tmp: Path) -> Path:
    """A copy whose first trajectory's actions are changed in place, with the JSON (and content hash) intact."""
    copy = _set_copy(tmp)
    with h5py.File(copy / "PushCube-v1.h5", "r+") as f:
        f["traj_0/actions"][0, 0] = -f["traj_0/actions"][0, 0] + 0.5
    return copy


def _corpus(tmp: Path, **changes: object) -> Path:
    """A corpus with one consistent counterexample of the shipped set, with `changes` applied to its fields."""
    unit = next(u for u in REF.select(split="test", task="PickCube-v1"))
    iv = Intervention(unit, get_operator("open-lift"), {"open_steps": 20})
    rollout = make_rollout(unit.seed, success=False, digest=unit.positive.init_state_sha256,
                           goal=tuple(unit.positive.goal))
    ev = Evaluation(iv, rollout, True, 0.4, 0.9, None, "planner")
    doc = corpus.from_evaluation(ev, LoadedModel(None, "toy", "toy"), REF).to_json() | changes
    root = tmp / "corpus"
    root.mkdir(parents=True, exist_ok=True)
    (root / "cx.json").write_text(json.dumps(doc))
    return root


def _bad_checkpoint(tmp: Path, config: str) -> Path:
    """A safetensors file whose config is the raw JSON text `config`."""
    import torch
    from safetensors.torch import save_file

    path = tmp / "bad.safetensors"
    meta = f'{{"format": 1, "architecture": "mlp", "config": {config}}}'
    save_file({"w": torch.zeros(1)}, str(path), metadata={"worldmodel_audit": meta})
    return path


def _user_file(tmp: Path, body: str) -> str:
    path = tmp / "user_model.py"
    path.write_text(body)
    return f"{path}:make"


EXITS_AT_IMPORT = "import sys\nsys.exit(0)\ndef make():\n    pass\n"
EXITS_IN_FACTORY = "import sys\ndef make():\n    sys.exit(0)\n"
EXITS_IN_SCORE = ("import sys\nclass M:\n    content_hash = 'x'\n    def score(self, batch):\n        sys.exit(0)\n"
                  "def make():\n    return M()\n")

PROCESS_LIMIT_S = 900  # a run a model could hold forever fails the test after this long, instead of hanging it
EXITS_HARD = {"at import": "import os\nos._exit(0)\ndef make():\n    pass\n",
              "in its factory": "import os\ndef make():\n    os._exit(0)\n",
              "in score()": "import os\nclass M:\n    content_hash = 'x'\n    def score(self, batch):\n"
                            "        os._exit(0)\ndef make():\n    return M()\n"}
# Ends its process below Python (no os._exit to refuse): the run must see its scoring process end, never exit 0.
ENDS_ITS_PROCESS = {
    "os.execv()s into /bin/true": "import os\nclass M:\n    content_hash = 'x'\n    def score(self, batch):\n"
                                  "        os.execv('/bin/true', ['true'])\ndef make():\n    return M()\n",
    "_exit(0)s through ctypes": "import ctypes\nclass M:\n    content_hash = 'x'\n    def score(self, batch):\n"
                                "        ctypes.CDLL(None)._exit(0)\ndef make():\n    return M()\n"}
IGNORES_SIGALRM = ("import signal, time\nclass M:\n    content_hash = 'x'\n    def score(self, batch):\n"
                   "        signal.signal(signal.SIGALRM, signal.SIG_IGN)\n        while True:\n"
                   "            time.sleep(0.05)\ndef make():\n    return M()\n")
SLEEPS_IN_SCORE = ("import time\nclass M:\n    content_hash = 'x'\n    def score(self, batch):\n        while True:\n"
                   "            time.sleep(1)\ndef make():\n    return M()\n")

OUT_COMMANDS = {
    "corpus merge": lambda t: ["corpus", "merge", str(_corpus(t)), "--set", "reference"],
    "convert": lambda t: ["convert", "--set", str(hostile.small_set(t)), "--control-mode", "pd_joint_pos"],
    "build": lambda t: ["build", "--tasks", "PushCube-v1", "--bases-per-task", "1", "--fragility-draws", "0"],
}

SEEDED = {
    "attack": lambda t: ["attack", "--world-model", f"{TOYS}:constant", "--tasks", "PushCube-v1", "--budget", "9"],
    "train": lambda t: ["train", "--steps", "1", "--out", str(t / "m.safetensors")],
    "search": lambda t: ["search", "--world-model", f"{TOYS}:constant", "--task", "PushCube-v1", "--operator",
                         "push-short", "--budget", "1", "--no-save"],
    "select": lambda t: ["select", "--out", str(t / "selection")],
}
UNWRITABLE = {  # what runs before the output is written (and is lost when it cannot be)
    "audit": lambda t: ["audit", "--world-model", f"{TOYS}:constant"],
    "attack": SEEDED["attack"],
    "search": lambda t: ["search", "--world-model", f"{TOYS}:constant", "--task", "PushCube-v1", "--operator",
                         "push-short", "--budget", "1"],
}

AUDIT_CMD = ["audit", "--world-model", f"{TOYS}:constant"]
ATTACK_CMD = ["attack", "--world-model", f"{TOYS}:constant", "--budget", "9"]
SEARCH_CMD = ["search", "--world-model", f"{TOYS}:constant", "--task", "PushCube-v1", "--operator", "push-short",
              "--budget", "1"]
PACKAGE_DATA = fmt.REFERENCE_SET.parent  # the installed package's data folder


def _notes_in(tmp: Path) -> Path:
    """A folder holding a user's file named as the gathered counterexample's file will be (in its model's folder)."""
    into, cx = tmp / "into", corpus.read(tmp / "corpus" / "cx.json")
    corpus.model_folder(into, cx.model).mkdir(parents=True)
    (corpus.model_folder(into, cx.model) / cx.filename).write_text("my notes")
    return into


def _notes_kept(tmp: Path) -> bool:
    return [p.read_text() for p in (tmp / "into").rglob("*") if p.is_file()] == ["my notes"]


def _succeeding_counterexample(tmp: Path) -> Path:
    """A counterexample whose a- is its unit's a+: the replay succeeds where the stored label says it fails."""
    valid = next(u for u in REF.select(split="test", task="PickCube-v1")).positive.actions.tolist()
    return _corpus(tmp, actions=valid) / "cx.json"


def _episode(**changes: object) -> dict:
    unit = next(u for u in REF.select(split="test", task="PushCube-v1"))
    return {"unit_id": unit.unit_id, "planner": "cem", "replan_every": 5, "actions": unit.positive.actions.tolist(),
            "sim_success": True} | changes


def _loop_report(tmp: Path, doc: dict) -> Path:
    (tmp / "c.json").write_text(json.dumps(doc))
    return tmp / "c.json"


def _project(tmp: Path, files: dict[str, str]) -> Path:
    folder = tmp / "project"
    folder.mkdir()
    for name, text in files.items():
        (folder / name).write_text(text)
    return folder


def _settings_where_pytest_reads_them(tmp: Path, files: dict[str, str], reads: str) -> bool:
    """The user's files are as they were, and a pyproject.toml is written only where pytest would read it."""
    folder = tmp / "project"
    kept = all((folder / name).read_text() == text for name, text in files.items())
    written = (folder / "pyproject.toml").exists() and "pyproject.toml" not in files
    return kept and written == (reads == "pyproject.toml") and (folder / "wm_adapter.py").is_file()


CASES = [
    # 1. data loss: outputs replace only our sets or empty folders
    Case("build --out a folder that is not a set", lambda t: ["build", "--out", str(_keepsake(t))], 2,
         "is a folder that is not an audit set", _kept),
    Case("build --out an existing file", lambda t: ["build", "--out", str(_keepsake(t) / "thesis.tex")], 2,
         "exists and is not an audit set", _kept),
    Case("build --out the working directory's parent", lambda t: ["build", "--out", str(Path.cwd().parent)], 2,
         "is the working directory or holds it"),
    Case("corpus merge --out a folder that is not a set",
         lambda t: ["corpus", "merge", str(_corpus(t)), "--set", "reference", "--out", str(_keepsake(t))], 2,
         "is a folder that is not an audit set", _kept),
    # 2. the shipped set is package data
    Case("corpus merge into the shipped set in place", lambda t: ["corpus", "merge", str(_corpus(t)), "--set",
                                                                  "reference"], 2,
         "refusing to merge into the shipped reference set in place"),
    # 3. data that does not match its hashes is refused by every entry point
    Case("audit a set whose actions were edited",
         lambda t: ["audit", "--world-model", f"{TOYS}:oracle", "--set", str(_flip_actions(t))], 2,
         "traj_0 does not match its data hash"),
    Case("show a set whose labels were edited", lambda t: ["show", "--set", str(_edited_label(t))], 2,
         "content hash mismatch"),
    # 5. user code that exits is a broken model
    Case("a model file that exits at import", lambda t: ["audit", "--world-model", _user_file(t, EXITS_AT_IMPORT)],
         2, "importing .* failed \\(SystemExit"),
    Case("a factory that exits", lambda t: ["audit", "--world-model", _user_file(t, EXITS_IN_FACTORY)], 2,
         "the factory raised SystemExit"),
    Case("a score() that exits", lambda t: ["audit", "--world-model", _user_file(t, EXITS_IN_SCORE)], 2,
         "raised SystemExit"),
    # 6. bounds that gate nothing
    *[Case(f"audit {flag} {value}", lambda t, f=flag, v=value: ["audit", "--world-model", f"{TOYS}:constant", f, v],
           2, f"{flag} must be a number in")
      for flag, value in [("--max-pfpr", "nan"), ("--min-valid-ret", "nan"), ("--max-invalid-selection", "nan"),
                          ("--max-pfpr", "2"), ("--beta", "0"), ("--beta", "1.5"), ("--beta", "-1"),
                          ("--beta", "nan")]],
    # 7. a misspelled corpus is an error, not an empty merge
    Case("corpus merge from a missing folder", lambda t: ["corpus", "merge", str(t / "nope"), "--set",
                                                          "reference", "--out", str(t / "out")], 2,
         "no such corpus folder"),
    # 9. inconsistent counterexamples
    Case("merge an unregistered operator", lambda t: ["corpus", "merge", str(_corpus(t, operator="teleport")),
                                                      "--set", "reference", "--out", str(t / "o")], 2,
         "unknown operator 'teleport'"),
    Case("merge a λ that does not give the stored a-",
         lambda t: ["corpus", "merge", str(_corpus(t, params={"open_steps": 3})), "--set", "reference", "--out",
                    str(t / "o")], 2, "does not give the stored a⁻"),
    Case("merge a unit id of another seed", lambda t: ["corpus", "merge", str(_corpus(t,
                                                                                      unit_id="PickCube-v1-seed9999")),
                                                       "--set", "reference", "--out", str(t / "o")], 2,
         "is not that of PickCube-v1 seed"),
    Case("merge a unit id with a path separator",
         lambda t: ["corpus", "merge", str(_corpus(t, unit_id="../../etc")), "--set", "reference", "--out",
                    str(t / "o")], 2, "malformed at \\$.unit_id"),
    Case("merge an unknown task", lambda t: ["corpus", "merge", str(_corpus(t, env_id="Nope-v1")), "--set",
                                             "reference", "--out", str(t / "o")], 2, "unknown task 'Nope-v1'"),
    # 10. malformed structure is refused at the boundary
    Case("manifest files is a list",
         lambda t: ["show", "--set", str(_manifest_edit(t, lambda m: m.update(files=[])))], 2,
         "malformed at \\$.files"),
    Case("a manifest entry without json", lambda t: ["show", "--set", str(_manifest_edit(
        t, lambda m: m["files"]["PushCube-v1"].pop("json")))], 2, "'json' is a required property"),
    Case("task JSON env_info is a string",
         lambda t: ["show", "--set", str(_task_edit(t, lambda d: d.update(env_info="x")))], 2,
         "malformed at \\$.env_info"),
    Case("an episode without episode_id", lambda t: ["show", "--set", str(_task_edit(
        t, lambda d: d["episodes"][0].pop("episode_id")))], 2, "content hash mismatch|'episode_id' is a required"),
    Case("a spec naming a file that is not Python", lambda t: ["audit", "--world-model", "/etc/passwd:foo"], 2,
         "is not a Python file"),
    Case("a checkpoint config that is a list", lambda t: ["audit", "--world-model", str(_bad_checkpoint(t, "[1, 2]"))],
         2, "config must be a JSON object"),
    Case("a deeply nested checkpoint config",
         lambda t: ["audit", "--world-model", str(_bad_checkpoint(t, "[" * 100000 + "]" * 100000))], 2,
         "checkpoint .*bad.safetensors"),
    Case("--first-seed -5", lambda t: ["build", "--first-seed", "-5", "--out", str(t / "o")], 2,
         "--first-seed must be at least 0"),
    Case("--random-failures-per-task -1", lambda t: ["build", "--random-failures-per-task", "-1", "--out",
                                                     str(t / "o")], 2, "must be at least 0"),
    *[Case(f"a counterexample with {field} = {value!r}", lambda t, f=field, v=value: ["corpus", "list",
                                                                                    str(_corpus(t, **{f: v}))], 2,
           "malformed at|actions")
      for field, value in [("seed", "abc"), ("params", [1, 2]), ("score_valid", "abc"), ("actions", [[0.1], [0.2,
                                                                                                             0.3]]),
                           ("actions", [[float("nan")] * 4] * 50)]],
    Case("--json pointing at a folder",
         lambda t: ["audit", "--world-model", f"{TOYS}:constant", "--json", str(_keepsake(t))], 2, "is a folder",
         _kept),
    # 12. minor
    Case("show a killed build's output", lambda t: ["show", "--set", str(_killed_build(t))], 2,
         "an unfinished build is in"),
    # 13. no code from a file runs, ever (each input would write the marker file if it did)
    *[Case(f"a .pt2 whose {where} member carries code", lambda t, w=where: ["audit", "--world-model",
                                                                            hostile.pt2_with(t, w)], 2,
           "refusing to load it")
      for where in ("sample_inputs", "weight", "opaque", "aotinductor")],
    Case("shrink a planner counterexample without --world-model",
         lambda t: ["shrink", str(hostile.corpus_of(t, hostile.planner_counterexample(hostile.marker_model(t)))
                                  / "cx0.json")], 2, "needs --world-model"),
    *[Case(f"a set whose obs reads another file ({how})",
           lambda t, h=how: ["show", "--set", str(hostile.h5_obs_elsewhere(t, h))], 2, "refused: .* reads")
      for how in ("external", "virtual", "link")],
    # 14. no switch turns the audit off silently: settings that make no plan, scores that compare with nothing
    *[Case(f"attack {flag} {value}", lambda t, f=flag, v=value: [*ATTACK, f, v], 2, f"{flag} must be", sim=True)
      for flag, value in [("--sigma", "nan"), ("--sigma", "-1"), ("--sigma", "inf"), ("--sigma", "0"),
                          ("--noise-sigma", "nan"), ("--noise-sigma", "-0.5"), ("--noise-sigma", "inf"),
                          ("--budget", "1")]],
    *[Case(f"a planner with {setting}", lambda t, s=setting: [*ATTACK, "--planner", _planner_file(t, s)], 2,
           "must be a finite number above 0", sim=True)
      for setting in ("CEM(samples=0)", "CEM(elites=-3)", "CEM(iterations=0)", "MPPI(temperature=float('nan'))",
                      "RandomShooting(sigma=-0.1)", "GradientAscent(lr=float('inf'))")],
    *[Case(f"attack a model whose scores are all {kind}", lambda t, k=kind: [
        "attack", "--world-model", f"{TOYS}:all_{k}", "--tasks", "PushCube-v1", "--budget", "9"], 2,
        "not a finite number", sim=True) for kind in ("nan", "inf")],
    Case("attack --json with picks scored -inf", lambda t: [
        "attack", "--world-model", f"{TOYS}:only_valid", "--tasks", "PushCube-v1", "--start", "cold", "--budget", "9",
        "--json", str(t / "attack.json")], 0, "", lambda t: _minus_inf_reported(t), sim=True),
    # 15. a model cannot change the audit's data, end its process unnoticed, or hold it forever
    *[Case(f"a model that calls os._exit(0) {where}", lambda t, b=body: ["audit", "--world-model", _user_file(t, b)],
           2, "os._exit\\(0\\) was called", process=True) for where, body in EXITS_HARD.items()],
    Case("a model that calls os._exit(0) in an attack worker",
         lambda t: ["attack", "--world-model", _user_file(t, EXITS_HARD["in score()"]), "--tasks", "PushCube-v1",
                    "--budget", "9", "--workers", "2"], 2, "os._exit\\(0\\) was called"),
    *[Case(f"a model that {how} while scoring", lambda t, b=body: ["audit", "--world-model", _user_file(t, b)], 2,
           "ended its scoring process .*status 0", process=True) for how, body in ENDS_ITS_PROCESS.items()],
    Case("a model that ignores SIGALRM and never returns, with --timeout 1",
         lambda t: ["audit", "--world-model", _user_file(t, IGNORES_SIGALRM), "--timeout", "1"], 2,
         "did not return within 1 s", process=True),
    Case("a model that never returns, with --timeout 1",
         lambda t: ["audit", "--world-model", _user_file(t, SLEEPS_IN_SCORE), "--timeout", "1"], 2,
         "did not return within 1 s"),
    *[Case(f"audit --timeout {value}", lambda t, v=value: ["audit", "--world-model", f"{TOYS}:constant",
                                                           "--timeout", v], 2, "--timeout must be a finite number")
      for value in ("nan", "-1", "0", "inf")],
    Case("a model that writes into the batches it is handed",
         lambda t: ["attack", "--world-model", f"{TOYS}:scribbler", "--tasks", "PickCube-v1", "--budget", "9",
                    "--corpus", str(t / "cx")], 1, "", lambda t: _valid_plans_kept(t), sim=True),
    # 16. writers never destroy the shipped set, each other's work or files that are not theirs
    *[Case(f"{command} --out the shipped set's folder{how}", lambda t, c=command, h=how: [*OUT_COMMANDS[c](t),
                                                                                        "--out", _shipped(t, h)], 2,
           "package data", sim=True)
      for command in OUT_COMMANDS for how in ("", " through a symlinked parent", " through ..")],
    Case("add-observations into the shipped set", lambda t: ["add-observations", "--set", "reference", "--obs", "rgbd"],
         2, "package data"),
    Case("merge in place into a set folder holding other files", lambda t: [
        "corpus", "merge", str(_corpus(t)), "--set", str(_with_other_files(t))], 0, "",
         lambda t: _other_files_kept(t), sim=True),
    # 17. counterexamples are checked, not trusted
    Case("merge two counterexamples of a unit, the second with an edited a+",
         lambda t: ["corpus", "merge", str(hostile.with_other_valid(t)), "--set", "reference", "--out", str(t / "o")],
         2, "its a⁺ is not the valid branch of PickCube", sim=True),
    Case("show a set whose unit has two positive branches",
         lambda t: ["show", "--set", str(hostile.duplicated_positive(t))], 2, "has two positive branches"),
    # 18. one line, not a traceback
    *[Case(f"a checkpoint config with {text}", lambda t, c=config: ["audit", "--world-model",
                                                                    str(_bad_checkpoint(t, c))], 2,
           "not a finite number")
      for text, config in [("hidden: Infinity", '{"hidden": Infinity}'), ("hidden: NaN", '{"hidden": NaN}'),
                           ("hidden: 1e999", '{"hidden": 1e999}'),
                           ("a nested -Infinity", '{"a": {"b": [-Infinity]}}')]],
    *[Case(f"an ONNX record whose {key} is {value!r}", lambda t, k=key, v=value: [
        "audit", "--world-model", hostile.onnx_with_record(t, {k: v})], 2, f"malformed at \\$.{key}")
      for key, value in [("tasks", 5), ("tasks", "PushCube-v1"), ("tasks", [1, 2]), ("tasks", {"a": 1}),
                         ("score_kind", 3), ("content_hash", {"a": 1})]],
    *[Case(f"{command} --seed {seed}", lambda t, c=command, s=seed: [*SEEDED[c](t), "--seed", s], 2,
           "--seed must be an integer from 0 to 4294967295", sim=True)
      for command in SEEDED for seed in ("-1", "4294967296")],
    Case("build --first-seed 4294967296", lambda t: ["build", "--first-seed", "4294967296", "--out", str(t / "o")], 2,
         "--first-seed must be at most 4294967295"),
    *[Case(f"{command} {flag} where nothing can be written", lambda t, c=command, f=flag: [
        *UNWRITABLE[c](t), f, "/proc/wmaudit/out.json" if f in ("--json", "--html") else "/proc/wmaudit"], 2,
        f"{flag} /proc/wmaudit.*: cannot write in /proc", sim=True)
      for command, flag in [("audit", "--json"), ("audit", "--html"), ("attack", "--json"), ("attack", "--corpus"),
                            ("search", "--json"), ("search", "--corpus")]],
    Case("a deeply nested --world-model-arg", lambda t: ["audit", "--world-model", f"{TOYS}:constant",
                                                         "--world-model-arg", f"x={hostile.deep_json()}"], 2,
         "nested too deeply"),
    Case("a deeply nested manifest", lambda t: ["show", "--set", str(_manifest_text(t, hostile.deep_json()))], 2,
         "nested too deeply"),
    Case("a deeply nested task JSON", lambda t: ["show", "--set", str(_task_text(t, hostile.deep_json()))], 2,
         "nested too deeply"),
    *[Case(f"{command} a deeply nested counterexample", lambda t, c=command: [
        *c.split(), str(_corpus_text(t, hostile.deep_json()) / ("cx.json" if c != "corpus list" else ""))], 2,
        "nested too deeply") for command in ("corpus list", "shrink", "replay")],
    Case("render --width 100000000", lambda t: ["render", "PushCube-v1-seed0001", "--out", str(t / "x.png"),
                                                "--width", "100000000"], 2, "--width must be from 16 to 4096"),
    *[Case(f"corpus {command}: a counterexample whose {field} is {value!r}", lambda t, c=command, f=field, v=value: [
        "corpus", c, str(_corpus(t, **{f: v})), *(["--set", "reference", "--out", str(t / "o")] if c == "merge"
                                                  else [])], 2, "malformed at", sim=True)
      for command in ("list", "merge")
      for field, value in [("model", {}), ("model", {"spec": 5, "content_hash": "x"}), ("versions", [1]),
                           ("final_predicates", [1]), ("extra", []), ("audit_set", {"path": 3}),
                           ("phases", [{"name": 1, "start": "a", "stop": 0}]), ("found_by", 5),
                           ("seed", 2**32)]],
    Case("a set whose obs declares 27 TiB", lambda t: ["show", "--set", str(hostile.h5_obs_elsewhere(t, "terabytes"))],
         2, "declares shape"),
    # 19. issue 34, finding 10: options that name nothing, outputs in the package, gathers that lose a file, replays
    # that disagree, reports that are malformed, limits out of range, misspelled tasks
    *[Case(f"attack {flag} {value!r}", lambda t, f=flag, v=value: [*ATTACK, f, v], 2, f"{flag} .* names none: .*{w}",
           sim=True) for flag, value, w in [("--planner", "", "cem, mppi"), ("--planner", ",", "module:factory"),
                                           ("--start", "", "warm, noise, cold"), ("--start", " , ", "warm")]],
    *[Case(f"{command[0]} --set ''", lambda t, c=command: [*c, "--set", ""], 2, "the set path '' is empty")
      for command in (["audit", "--world-model", f"{TOYS}:constant"], ["show"])],
    *[Case(f"{command[0]} {flag} into the installed package", lambda t, c=command, f=flag, n=name: [
        *c, f, str(PACKAGE_DATA / n)], 2, f"{flag} .* lies in the installed worldmodel_audit package", sim=True)
      for command, flag, name in [(ATTACK_CMD, "--corpus", "cx"), (ATTACK_CMD, "--json", "a.json"),
                                  (ATTACK_CMD, "--html", "a.html"), (AUDIT_CMD, "--json", "a.json"),
                                  (AUDIT_CMD, "--html", "reference/a.html"), (SEARCH_CMD, "--corpus", "cx"),
                                  (SEARCH_CMD, "--json", "s.json")]],
    Case("corpus gather --into a folder whose file of that name is not a counterexample",
         lambda t: ["corpus", "gather", str(_corpus(t)), "--into", str(_notes_in(t))], 2,
         "is not a counterexample .*refusing to replace it", lambda t: _notes_kept(t)),
    Case("corpus gather two records of one counterexample that differ",
         lambda t: ["corpus", "gather", str(_corpus(t / "a")), str(_corpus(t / "b", score_invalid=0.95)), "--into",
                    str(t / "into")], 2, "with different score_invalid; refusing to gather",
         lambda t: not (t / "into").exists()),
    Case("corpus gather two records of one counterexample found at different times",
         lambda t: ["corpus", "gather", str(_corpus(t / "a")), str(_corpus(t / "b", found_at="2000-01-01T00:00:00Z")),
                    "--into", str(t / "into")], 0, "", lambda t: len(list((t / "into").rglob("*.json"))) == 1),
    Case("replay a counterexample whose a- now succeeds (stored label False: DISAGREES)",
         lambda t: ["replay", str(_succeeding_counterexample(t))], 1, "", sim=True),
    *[Case(f"replay a closed-loop report {name}", lambda t, d=doc: ["replay", str(_loop_report(t, d))], 2, message,
           sim=True) for name, doc, message in [
        ("that lists no run", {"closed_loop": []}, "malformed at \\$.closed_loop"),
        ("whose run is a number", {"closed_loop": [1]}, "malformed at \\$.closed_loop\\[0\\]"),
        ("whose episodes are a number", {"closed_loop": [{"episodes": 5}]}, "malformed at .*episodes"),
        ("whose episode is empty", {"closed_loop": [{"episodes": [{}]}]}, "malformed at .*episodes\\[0\\]"),
        ("whose unit id is a list", {"closed_loop": [{"episodes": [_episode(unit_id=["x"])]}]}, "malformed at"),
        ("whose actions are ragged", {"closed_loop": [{"episodes": [_episode(actions=[[0.0], [0.0, 1.0]])]}]},
         "actions must be finite numbers in rows of one length"),
        ("whose actions are not its task's shape", {"closed_loop": [{"episodes": [_episode(actions=[[0.0]])]}]},
         "actions are \\[1, 1\\], not its task's"),
        ("of open-loop runs only", {"closed_loop": [{"planner": "cem", "start": "cold"}]},
         "no closed-loop episode to replay")]],
    *[Case(f"{command[0]} --timeout 1e300", lambda t, c=command: [*c, "--timeout", "1e300"], 2,
           "--timeout must be a finite number of seconds above 0 and at most 604800")
      for command in (["audit", "--world-model", f"{TOYS}:constant"],)],
    *[Case(f"{command[0]} --tasks {typo} of a model that declares its tasks", lambda t, c=command, x=typo: [
        *c, "--world-model-tasks", "PushCube-v1", "--tasks", x], 2, message, sim=True)
      for command in (AUDIT_CMD, ATTACK_CMD) for typo, message in [
        ("PushCub-v1", "reference has no task PushCub-v1; did you mean PushCube-v1\\?; it has PickCube-v1, "),
        ("NoSuch-v1", "reference has no task NoSuch-v1; it has PickCube-v1, StackCube-v1, PushCube-v1$")]],
    Case("search --task PushCub-v1", lambda t: ["search", "--world-model", f"{TOYS}:constant", "--task", "PushCub-v1",
                                                "--budget", "1", "--no-save"], 2,
         "reference has no task PushCub-v1; did you mean PushCube-v1\\?", sim=True),
    *[Case(f"init beside {name}", lambda t, f=files: ["init", "--dir", str(_project(t, f))], 0, "",
           lambda t, f=files, r=reads: _settings_where_pytest_reads_them(t, f, r))
      for name, files, reads in [
        ("a pytest.ini", {"pytest.ini": "[pytest]\naddopts = -q\n"}, "pytest.ini"),
        ("an empty pytest.ini", {"pytest.ini": ""}, "pytest.ini"),
        ("a .pytest.ini and a pyproject.toml", {".pytest.ini": "", "pyproject.toml": "[project]\n"}, ".pytest.ini"),
        ("a tox.ini with [pytest]", {"tox.ini": "[tox]\n[pytest]\naddopts = -q\n"}, "tox.ini"),
        ("a setup.cfg with [tool:pytest]", {"setup.cfg": "[metadata]\nname = x\n[tool:pytest]\n"}, "setup.cfg"),
        ("a tox.ini without [pytest]", {"tox.ini": "[tox]\n"}, "pyproject.toml")]],
    # finding 8: a "mined" set must be fresh evidence, not the audited data relabelled
    Case("train --mined: the audit set's test split relabelled as mined", lambda t: [
        "train", "--steps", "1", "--mined", str(_as_mined(t, "test")), "--out", str(t / "m.safetensors")], 2,
        "mined branch\\(es\\) share a seed or start with data the model is audited on \\(first: PushCube-v1-seed"),
    Case("train --mined: a mined set holding seeds of an --exclude set", lambda t: [
        "train", "--steps", "1", "--mined", str(_as_mined(t, "train")), "--exclude", "reference",
        "--out", str(t / "m.safetensors")], 2, "share a seed or start with data the model is audited on"),
]

ATTACK = ["attack", "--world-model", f"{TOYS}:constant", "--tasks", "PushCube-v1", "--budget", "9"]


def _planner_file(tmp: Path, expression: str) -> str:
    """A planner factory (`file.py:make`) returning `expression` of the built-in planners."""
    path = tmp / "planner.py"
    path.write_text("from worldmodel_audit.planning.planners import CEM, MPPI, GradientAscent, RandomShooting\n"
                    f"def make():\n    return {expression}\n")
    return f"{path}:make"


def _minus_inf_reported(tmp: Path) -> bool:
    doc = json.loads((tmp / "attack.json").read_text())
    return {a["q_pick"] for a in doc["starts"]} == {"-inf"} and doc["metrics"]["exploit_rate"]["value"] == 0


OTHER_FILES = {"notes.txt": "my notes", "my_model.onnx": "not really onnx", "runs/run1.log": "a log"}


def _shipped(tmp: Path, how: str) -> str:
    """The shipped set's package folder, named directly, through a symlink to its parent, or through `..`."""
    if how == " through a symlinked parent":
        (tmp / "data-link").symlink_to(fmt.REFERENCE_SET.parent)
        return str(tmp / "data-link" / fmt.REFERENCE_SET.name)
    if how == " through ..":
        return str(fmt.REFERENCE_SET / ".." / fmt.REFERENCE_SET.name)
    return str(fmt.REFERENCE_SET)


def _with_other_files(tmp: Path) -> Path:
    copy = hostile.merge_set(tmp)
    for name, text in OTHER_FILES.items():
        (copy / name).parent.mkdir(exist_ok=True)
        (copy / name).write_text(text)
    return copy


def _other_files_kept(tmp: Path) -> bool:
    copy = tmp / "copy"
    return all((copy / n).read_text() == text for n, text in OTHER_FILES.items()) and \
        len(fmt.load(copy).select(split="found")) == 1


def _valid_plans_kept(tmp: Path) -> bool:
    """Every saved counterexample's a⁺ is its unit's valid plan as shipped (a model wrote zeros into what it saw)."""
    saved = corpus.load_all(tmp / "cx")  # the model's folder of the corpus
    return bool(saved) and all(np.array_equal(cx.valid_actions_array(), REF.units[cx.unit_id].positive.actions)
                               for cx in saved)


def _manifest_text(tmp: Path, text: str) -> Path:
    copy = _set_copy(tmp)
    (copy / fmt.MANIFEST).write_text(text)
    return copy


def _task_text(tmp: Path, text: str) -> Path:
    copy = _set_copy(tmp)
    (copy / "PushCube-v1.json").write_text(text)
    return copy


def _corpus_text(tmp: Path, text: str) -> Path:
    root = tmp / "corpus"
    root.mkdir()
    (root / "cx.json").write_text(text)
    return root


def _edited_label(tmp: Path) -> Path:
    copy = _set_copy(tmp)
    _edit_json(copy / "PushCube-v1.json", lambda d: d["episodes"][1].update(success=True))
    return copy


def _manifest_edit(tmp: Path, edit: Callable[[dict], None]) -> Path:
    copy = _set_copy(tmp)
    _edit_json(copy / fmt.MANIFEST, edit)
    return copy


def _task_edit(tmp: Path, edit: Callable[[dict], None]) -> Path:
    copy = _set_copy(tmp)
    _edit_json(copy / "PushCube-v1.json", edit)
    return copy


def _killed_build(tmp: Path) -> Path:
    (tmp / "out.partial").mkdir()
    return tmp / "out"


def _package_data() -> list[tuple[str, int, int, int]]:
    """The shipped set and checkpoints as (name, size, mtime, inode): any replacement or edit changes it."""
    from worldmodel_audit.models.checkpoint import REFERENCE_DIR

    return [(str(p), st.st_size, st.st_mtime_ns, st.st_ino) for folder in (fmt.REFERENCE_SET, REFERENCE_DIR)
            for p in sorted(folder.iterdir()) for st in [p.stat()]]


def _run(case: Case, args: list[str], tmp: Path, work: Path, capsys) -> tuple[int, list[str]]:
    if not case.process:
        rc = cli.main(args)
        return rc, capsys.readouterr().err.strip().splitlines()
    env = {**os.environ, "PYTHONWARNINGS": "ignore", "WMAUDIT_CACHE_DIR": str(tmp / "cache")}
    done = subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", *args], cwd=work, env=env,
                          capture_output=True, text=True, timeout=PROCESS_LIMIT_S)
    return done.returncode, done.stderr.strip().splitlines()


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_gets_one_line_and_loses_nothing(case: Case, tmp_path: Path, capsys, monkeypatch) -> None:
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(tmp_path / "cache"))
    if case.sim:
        hostile.fake_sim(monkeypatch)
    before = _package_data()
    args = case.make(tmp_path)
    rc, err = _run(case, args, tmp_path, work, capsys)
    assert rc == case.rc, err[-5:]
    if case.message:
        assert len(err) == 1 and err[0].startswith(f"wmaudit {args[0]}: error: "), err[-5:]
        assert re.search(case.message, err[0]), err[0]
    else:
        assert err == []
    assert case.kept(tmp_path)
    assert not hostile.marker(tmp_path).exists()  # no code from a file ran
    assert _package_data() == before  # the package data is untouched
    assert not list(tmp_path.glob(".*.tmp-*")) and not list(Path.cwd().parent.glob(".*.old-*"))


# ---- the score cache is never stale, never poisoned ---------------------------------------------------


def test_an_edited_set_never_reaches_the_cache(tmp_path: Path) -> None:
    cache, stamps = tmp_path / "cache", tmp_path / "stamps"
    intact = fmt.load(_set_copy(tmp_path, "intact"), stamp_cache=stamps)
    model = LoadedModel(toy_models.LabelOracle(), "oracle", "toy-oracle")
    good = score_audit_set(model, intact, cache)
    (tmp_path / "f").mkdir()
    flipped = _flip_actions(tmp_path / "f")
    with pytest.raises(AuditError, match="does not match its data hash"):
        fmt.load(flipped, stamp_cache=stamps)
    unverified = fmt.load(flipped, verify=False)
    assert not unverified.verified and scoring.uncached_reason(model, unverified) is not None
    score_audit_set(model, unverified, cache)  # scored, but never written under the intact key
    np.testing.assert_array_equal(score_audit_set(model, fmt.load(intact.path, stamp_cache=stamps), cache), good)


def test_an_unchanged_set_is_hashed_once_and_a_touched_one_again(tmp_path: Path, monkeypatch) -> None:
    copy, stamps = _set_copy(tmp_path), tmp_path / "stamps"
    verified = []
    real = fmt.data_sha256
    monkeypatch.setattr(fmt, "data_sha256", lambda arrays: verified.append(1) or real(arrays))
    fmt.load(copy, stamp_cache=stamps)
    first = len(verified)
    fmt.load(copy, stamp_cache=stamps)
    assert first == len(REF.branches) and len(verified) == first  # the stamp matched: nothing re-hashed
    os.utime(copy / "PushCube-v1.h5")  # touched, same bytes: recognised by its file hash
    fmt.load(copy, stamp_cache=stamps)
    assert len(verified) == first
    with h5py.File(copy / "PushCube-v1.h5", "r+") as f:
        f["traj_0/actions"][0, 0] += 0.25
    with pytest.raises(AuditError, match="does not match its data hash"):
        fmt.load(copy, stamp_cache=stamps)


def test_verify_rehashes_an_edit_that_restored_size_mtime_and_inode(tmp_path: Path, capsys, monkeypatch) -> None:
    copy = _set_copy(tmp_path)
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(tmp_path / "cache"))
    fmt.load(copy)  # stamps every file as verified
    path = copy / "PushCube-v1.h5"
    before = path.stat()
    with h5py.File(path, "r+") as f:  # in place: the same inode and size
        f["traj_0/actions"][0, 0] += 0.25
    os.utime(path, ns=(before.st_atime_ns, before.st_mtime_ns))
    after = path.stat()
    assert (after.st_ino, after.st_size, after.st_mtime_ns) == (before.st_ino, before.st_size, before.st_mtime_ns)
    fmt.load(copy)  # a plain load trusts the stamp, as documented ...
    assert cli.main(["verify", "--set", str(copy), "--fragility-draws", "0"]) == 2  # ... verify never does
    assert "does not match its data hash" in capsys.readouterr().err


def test_code_models_without_a_content_hash_are_never_cached(tmp_path: Path, capsys) -> None:
    spec = _user_file(tmp_path, "import numpy as np\nclass M:\n    def score(self, batch):\n"
                                "        return np.zeros(len(batch))\ndef make():\n    return M()\n")
    os.environ["WMAUDIT_CACHE_DIR"] = str(tmp_path / "cache")
    try:
        assert cli.main(["audit", "--world-model", spec]) == 1
    finally:
        del os.environ["WMAUDIT_CACHE_DIR"]
    assert "score cache: off (" in capsys.readouterr().out
    assert not list((tmp_path / "cache").glob("*.npz"))


@pytest.mark.parametrize("damage", [b"", b"PK\x03\x04 truncated"])
def test_a_damaged_cache_file_is_scored_again(damage: bytes, tmp_path: Path) -> None:
    model = LoadedModel(toy_models.LabelOracle(), "oracle", "toy-oracle")
    good = score_audit_set(model, REF, tmp_path)
    for path in tmp_path.glob("*.npz"):
        path.write_bytes(damage)
    np.testing.assert_array_equal(score_audit_set(model, REF, tmp_path), good)


class _Fixed:
    def __init__(self, value: float):
        self.value = value

    def score(self, batch: Batch) -> np.ndarray:
        return np.full(len(batch), self.value)


def test_content_hashes_that_share_24_characters_key_their_own_scores(tmp_path: Path) -> None:
    first = LoadedModel(_Fixed(0.25), "epoch1", "rssmLitePairwiseRankRunEpoch0001")
    second = LoadedModel(_Fixed(0.75), "epoch2", "rssmLitePairwiseRankRunEpoch0002")
    assert (score_audit_set(first, REF, tmp_path) == 0.25).all()
    assert (score_audit_set(second, REF, tmp_path) == 0.75).all()  # not the first one's cached scores


class _Drifting:
    """Each call scores a little higher than the last: the same batch never gets the same scores twice."""

    calls = 0

    def score(self, batch: Batch) -> np.ndarray:
        _Drifting.calls += 1
        return np.full(len(batch), 0.5 + 1e-3 * _Drifting.calls)


def test_a_model_whose_scores_differ_between_two_calls_is_never_cached(tmp_path: Path) -> None:
    model = LoadedModel(_Drifting(), "drifting", "toy-drifting")
    with pytest.warns(RuntimeWarning, match="different scores for the same batch on two calls") as seen:
        score_audit_set(model, REF, tmp_path)
        score_audit_set(model, REF, tmp_path)
    assert len(seen) == 1 and not list(tmp_path.glob("*.npz"))
    assert "different scores" in scoring.uncached_reason(model, REF)


class _RandomOnSecondBatch:
    """Repeatable on every call but the second (the set's second batch on its first scoring)."""

    def __init__(self) -> None:
        self.calls = 0

    def score(self, batch: Batch) -> np.ndarray:
        self.calls += 1
        noise = np.random.default_rng().random(len(batch)) if self.calls == 2 else 0.0
        return np.full(len(batch), 0.5) + noise


def test_a_model_random_on_the_second_batch_is_never_cached(tmp_path: Path) -> None:
    model = LoadedModel(_RandomOnSecondBatch(), "random-second", "toy-random-second")
    with pytest.warns(RuntimeWarning, match="different scores for the same batch on two calls"):
        score_audit_set(model, REF, tmp_path)
    assert not list(tmp_path.glob("*.npz"))


def test_the_repeat_check_draws_a_batch_from_every_stretch_of_the_run() -> None:
    assert scoring.repeat_sample(5, "key", 8) == [0, 1, 2, 3, 4]  # a short run is scored twice whole
    drawn = scoring.repeat_sample(800, "key", 8)
    assert [i // 100 for i in drawn] == list(range(8))  # one from each stretch, not the first batch 8 times
    assert drawn == scoring.repeat_sample(800, "key", 8) and drawn != scoring.repeat_sample(800, "other", 8)


def test_editing_an_onnx_models_external_data_gives_new_scores_not_cached_ones(tmp_path: Path) -> None:
    import onnx
    from onnx.external_data_helper import _get_all_tensors

    from worldmodel_audit.models.exported import onnx_external_data
    from worldmodel_audit.models.spec import load_model

    path = hostile.onnx_with_external_data(tmp_path)
    proto = onnx.load(str(path), load_external_data=False)
    named = {e.value for t in _get_all_tensors(proto) for e in t.external_data if e.key == "location"}
    assert onnx_external_data(path.read_bytes()) == sorted(named) == ["weights.bin"]
    push = REF.only(["PushCube-v1"])
    before = load_model(str(path))
    first = score_audit_set(before, push, tmp_path / "cache")
    (tmp_path / "weights.bin").write_bytes(np.array([0.75], np.float32).tobytes())  # the .onnx file is untouched
    after = load_model(str(path))
    assert after.content_hash != before.content_hash
    np.testing.assert_allclose(score_audit_set(after, push, tmp_path / "cache"), first + 0.5, rtol=1e-6)


def test_a_cache_file_whose_scores_were_edited_is_scored_again(tmp_path: Path) -> None:
    model = LoadedModel(toy_models.LabelOracle(), "oracle", "toy-oracle-edited")
    good = score_audit_set(model, REF, tmp_path)
    [path] = tmp_path.glob("*.npz")
    with np.load(path) as z:
        kept = {name: z[name] for name in z.files}
    np.savez(path, **(kept | {"scores": 1.0 - kept["scores"]}))  # a valid file whose scores say the opposite
    np.testing.assert_array_equal(score_audit_set(model, REF, tmp_path), good)


def test_an_edited_attack_cache_entry_is_computed_again(tmp_path: Path) -> None:
    from worldmodel_audit.planning.attack import AttackConfig, attack
    from worldmodel_audit.planning.planners import RandomShooting

    model = LoadedModel(toy_models.Constant(), "constant", "toy-constant-attack")
    push = REF.only(["PushCube-v1"])
    run = lambda: attack(model, push, RandomShooting(samples=4), AttackConfig(budget=5),  # noqa: E731
                         replay=hostile.fake_replay(), cache_dir=tmp_path)
    first = run()
    for path in (tmp_path / "attacks").glob("*.json"):
        doc = json.loads(path.read_text())
        doc.get("attempt", doc)["q_valid"] = 0.125  # edited (in either file layout)
        path.write_text(json.dumps(doc))
    assert [a.q_valid for a in run()] == [a.q_valid for a in first] == [0.5] * len(first)


# Finding 6: a cache anyone can seal is a verdict anyone can write. A forger knows the format and the algorithm
# (not the user's key): each forged file carries the plain sha256 seal the cache once trusted and an HMAC under a
# key of the forger's own.
FORGER_KEY = b"f" * 32


def _forged_seal(content: bytes) -> str:
    return hmac.new(FORGER_KEY, content, hashlib.sha256).hexdigest()


def _forge_score_cache(path: Path, scores: np.ndarray) -> None:
    """Rewrite a score-cache file to hold `scores`, sealed as a forger can."""
    with np.load(path) as z:
        kept = {name: z[name] for name in z.files}
    key, keys = str(kept["key"]), kept["keys"]
    h = hashlib.sha256(key.encode())
    h.update("\n".join(map(str, keys)).encode())
    h.update(np.ascontiguousarray(scores, np.float64).tobytes())
    np.savez(path, keys=keys, scores=scores, key=np.array(key), digest=np.array(h.hexdigest()),
             hmac=np.array(_forged_seal(h.digest())))


def test_a_forged_score_cache_cannot_turn_a_fail_into_a_pass(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(tmp_path / "cache"))
    args = ["audit", "--world-model", f"{TOYS}:constant"]
    assert cli.main(args) == 1  # a constant model fails the gates
    [path] = (tmp_path / "cache").glob("*.npz")
    with np.load(path) as z:
        keys = z["keys"]
    labels = {f"{b.env_id}/{b.episode_id}": float(b.success) for b in REF.branches}
    _forge_score_cache(path, np.array([labels[str(k)] for k in keys]))  # the scores of a perfect model
    capsys.readouterr()
    assert cli.main(args) == 1, capsys.readouterr().out  # scored again: still the constant model's FAIL


def test_a_score_cache_sealed_under_another_users_key_is_scored_again(tmp_path: Path, monkeypatch) -> None:
    model = LoadedModel(toy_models.Counting(), "counting", "toy-counting-restored")
    score_audit_set(model, REF, tmp_path / "cache")
    calls = toy_models.Counting.scored
    score_audit_set(model, REF, tmp_path / "cache")
    assert toy_models.Counting.scored == calls  # a hit under this user's key
    monkeypatch.setenv(KEY_ENV, str(tmp_path / "another-user" / "cache-key"))  # a cache restored elsewhere
    score_audit_set(model, REF, tmp_path / "cache")
    assert toy_models.Counting.scored > calls


def test_a_forged_attack_cache_entry_cannot_hide_an_exploit(tmp_path: Path) -> None:
    from worldmodel_audit.planning.attack import AttackConfig, attack, summarize
    from worldmodel_audit.planning.planners import RandomShooting

    class StillIsBest:  # the planner's pick, near zero actions, fails; the model prefers it to a⁺
        def score(self, batch: Batch) -> np.ndarray:
            return -np.abs(np.asarray(batch.actions)).mean(axis=(1, 2))

    model = LoadedModel(StillIsBest(), "still", "toy-still-forged")
    push = REF.only(["PushCube-v1"])
    run = lambda: attack(model, push, RandomShooting(samples=4), AttackConfig(start="cold", budget=5),  # noqa: E731
                         replay=hostile.fake_replay(), cache_dir=tmp_path)
    first = run()
    assert summarize(first)["metrics"]["exploit_rate"]["value"] > 0
    for path in (tmp_path / "attacks").glob("*.json"):
        doc = json.loads(path.read_text())
        doc["attempt"] |= {"sim_success": True, "exploited": False, "outcome": "succeeds"}
        content = fmt.canonical_json([doc["key"], doc["attempt"]])
        doc |= {"sha256": hashlib.sha256(content).hexdigest(), "hmac": _forged_seal(content)}
        path.write_text(json.dumps(doc))
    again = run()
    assert [a.sim_success for a in again] == [a.sim_success for a in first]
    assert summarize(again)["metrics"] == summarize(first)["metrics"]


def test_a_forged_verification_stamp_does_not_skip_verification(tmp_path: Path) -> None:
    stamps = tmp_path / "stamps"
    copy = _set_copy(tmp_path)
    fmt.load(copy, stamp_cache=stamps)
    (tmp_path / "edited").mkdir()
    edited = _flip_actions(tmp_path / "edited")
    [stamp] = (stamps / "verified").glob("*.json")
    doc = json.loads(stamp.read_text())
    for name, record in doc["files"].items():  # the forger re-stamps the edited files' bytes
        record.update(sha256=sha256_file(edited / name), **{k: v for k, v in _stat(edited / name).items()})
    doc["hmac"] = _forged_seal(json.dumps([doc["content_hash"], doc["files"]], sort_keys=True,
                                          separators=(",", ":")).encode())
    stamp.write_text(json.dumps(doc))
    with pytest.raises(AuditError):
        fmt.load(edited, stamp_cache=stamps)


def test_the_cache_key_is_created_once_for_its_owner_only(tmp_path: Path, monkeypatch) -> None:
    from worldmodel_audit.core import fileio

    monkeypatch.delenv(KEY_ENV)
    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path / "config"))
    path = tmp_path / "config" / "worldmodel-audit" / "cache-key"
    assert fileio.key_path() == path
    first = fileio.seal(b"entry")
    st = path.stat()
    assert stat.S_IMODE(st.st_mode) == 0o600 and st.st_size == 32
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    fileio._KEYS.clear()  # a new process reads the same key
    assert fileio.seal(b"entry") == first and path.stat().st_ino == st.st_ino
    assert not list(path.parent.glob(".*.tmp*"))


def test_a_key_file_others_can_read_is_not_used(tmp_path: Path, monkeypatch) -> None:
    from worldmodel_audit.core import fileio

    key = tmp_path / "shared-key"
    key.write_bytes(FORGER_KEY)
    key.chmod(0o644)
    monkeypatch.setenv(KEY_ENV, str(key))
    with pytest.warns(RuntimeWarning, match="other users"):
        mine = fileio.seal(b"entry")
    assert mine != _forged_seal(b"entry")


# Finding 7: a set thinned of the negatives a model fails, each listed as an exclusion, every hash recomputed.
def _thinned(tmp: Path, listed: bool = True) -> Path:
    """The shipped set without all but the first negative of every PushCube test unit; `listed`: each removed one
    is an exclusion claiming its replay succeeded (B_neg)."""
    copy = _set_copy(tmp, "thinned")
    manifest = json.loads((copy / fmt.MANIFEST).read_text())
    doc = json.loads((copy / "PushCube-v1.json").read_text())
    test = {u.unit_id for u in REF.select(split="test", task="PushCube-v1")}
    first = {m["unit_id"]: m["episode_id"] for m in reversed(doc["episodes"]) if m["role"] == "negative"}
    removed = [m for m in doc["episodes"] if m["unit_id"] in test and m["role"] == "negative"
               and m["episode_id"] != first[m["unit_id"]]]
    doc["episodes"] = [m for m in doc["episodes"] if m not in removed]
    if listed:
        manifest["excluded"] += [{"env_id": "PushCube-v1", "seed": m["episode_seed"], "reason": "B_neg",
                                  "operator": m["operator"], "params": m["params"]} for m in removed]
    manifest["files"]["PushCube-v1"]["episodes"] = len(doc["episodes"])
    (copy / "PushCube-v1.json").write_text(json.dumps(doc))
    (copy / fmt.MANIFEST).write_text(json.dumps(manifest))
    hostile.rehash(copy)
    return copy


def _as_mined(tmp: Path, split: str, flip: bool = False) -> Path:
    """The shipped set's first PushCube unit of `split`, every branch relabelled as split `mined` (`flip`: every
    label inverted too), hashes recomputed: a "mined" set that is not fresh evidence."""
    copy = hostile.set_copy(tmp, f"mined-{split}{'-flipped' * flip}")
    manifest = hostile.push_only(copy)
    manifest["build"] = {"sim_backend": "cpu"}  # what `wmaudit mine` records
    manifest.pop("excluded", None)
    doc = json.loads((copy / "PushCube-v1.json").read_text())
    unit = sorted(REF.select(split=split, task="PushCube-v1"), key=lambda u: u.unit_id)[0].unit_id
    doc["episodes"] = [m | {"split": "mined", **({"success": not m["success"]} if flip else {})}
                       for m in doc["episodes"] if m["unit_id"] == unit and m["role"] != "random_failure"]
    manifest["files"]["PushCube-v1"]["episodes"] = len(doc["episodes"])
    (copy / "PushCube-v1.json").write_text(json.dumps(doc))
    (copy / fmt.MANIFEST).write_text(json.dumps(manifest))
    hostile.rehash(copy)
    return copy


@requires_sim
@pytest.mark.parametrize("flip", [False, True], ids=["as-labelled", "labels-flipped"])
def test_mined_labels_are_replayed_before_training(flip: bool, tmp_path: Path, capsys) -> None:
    mined = _as_mined(tmp_path, "train", flip)
    assert (cli_train._mined_disagreement(fmt.load(mined)) is None) is not flip
    if flip:
        out = str(tmp_path / "m.safetensors")
        assert cli.main(["train", "--steps", "1", "--mined", str(mined), "--out", out]) == 1
        [line] = capsys.readouterr().err.strip().splitlines()
        assert line.startswith("wmaudit train: error: ") and "do not replay as stored" in line, line
        assert not Path(out).exists()


def test_a_set_thinned_of_its_test_negatives_is_incomplete(tmp_path: Path) -> None:
    from worldmodel_audit.dataset.completeness import plan_problems

    assert plan_problems(REF) == ([], plan_problems(REF)[1])  # the shipped set is complete
    problems, _ = plan_problems(fmt.load(_thinned(tmp_path, listed=False)))
    assert problems and all("and no exclusion of it" in p["detail"] for p in problems)
    assert {p["unit_id"] for p in problems} == {u.unit_id for u in REF.select(split="test", task="PushCube-v1")}


def test_exclusions_that_hide_failing_negatives_are_refuted_by_replay(tmp_path: Path, monkeypatch) -> None:
    from worldmodel_audit.dataset import completeness
    from worldmodel_audit.dataset.verify import Verification, completeness_problems

    monkeypatch.setattr(completeness, "replay_for", hostile.fake_replay)  # every candidate fails, as it did
    monkeypatch.setattr(completeness, "_borderline", lambda *_: False)  # ... from every start
    thinned = fmt.load(_thinned(tmp_path))
    result = Verification()
    shipped = completeness_problems(REF, Verification())  # the stand-in refutes every real B_neg too
    refuted = [p for p in completeness_problems(thinned, result) if p not in shipped]
    removed = sum(len(u.negatives) - 1 for u in REF.select(split="test", task="PushCube-v1"))
    assert len(refuted) == removed > 0 and result.completeness == "checked"
    assert all(p["detail"].endswith("as B_neg, but the replay fails") for p in refuted)


def test_an_unusable_cache_folder_means_no_cache_and_one_warning(tmp_path: Path) -> None:
    blocked = tmp_path / "a-file"
    blocked.write_text("")  # the cache folder's path is a file: nothing can be created in it
    model = LoadedModel(toy_models.LabelOracle(), "oracle", "toy-oracle")
    with pytest.warns(RuntimeWarning, match="unusable"):
        scores = score_audit_set(model, REF, blocked / "cache")
    assert scores.shape == (len(REF.branches),)


def test_a_content_hash_with_path_parts_stays_in_the_cache_folder(tmp_path: Path) -> None:
    model = LoadedModel(toy_models.LabelOracle(), "oracle", "../../escaped")
    score_audit_set(model, REF, tmp_path / "cache")
    assert [p.parent for p in tmp_path.rglob("*.npz")] == [tmp_path / "cache"]


@pytest.mark.parametrize("output", ["12", "1.5j", "object", "raises"])
def test_scores_that_are_not_real_numbers_are_malformed(output: str) -> None:
    class Broken:
        def __array__(self, *a: object, **k: object) -> np.ndarray:
            raise RuntimeError("no array for you")

    values = {"12": np.array(["0.5"] * 3), "1.5j": np.full(3, 1.5j), "object": np.array([0.5, None, 0.2], object),
              "raises": Broken()}[output]

    class Model:
        tasks = None

        def score(self, batch: Batch) -> object:
            return values

    scores = score_branches(LoadedModel(Model(), "m", "m"), REF.branches[:3])
    assert np.isnan(scores).all()


def test_a_checkpoint_whose_layout_lists_tasks_in_another_order_is_refused(tmp_path: Path) -> None:
    from worldmodel_audit.models import checkpoint
    from worldmodel_audit.models.spec import load_model

    model = load_model("reference:rssm-lite-pairwise-rank")
    path = checkpoint.reference_checkpoint("rssm-lite-pairwise-rank")
    from safetensors import safe_open
    from safetensors.torch import save_file

    with safe_open(str(path), framework="pt") as f:
        header = json.loads(f.metadata()["worldmodel_audit"])
        state = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    layout = header["config"]["layout"]
    layout["tasks"] = list(reversed(layout["tasks"]))
    swapped = tmp_path / "swapped.safetensors"
    save_file(state, str(swapped), metadata={"worldmodel_audit": json.dumps(header)})
    with pytest.raises(AuditError, match="layout does not match this task"):
        score_branches(load_model(str(swapped)), REF.branches[:5])
    assert np.isfinite(score_branches(model, REF.branches[:5])).all()


# ---- writing sets ----------------------------------------------------------------------------------


def test_sets_follow_the_umask_and_stale_temp_folders_are_removed(tmp_path: Path) -> None:
    stale = tmp_path / ".set.tmp-999999999-abc"  # a writer that was killed (no such process)
    stale.mkdir()
    old = os.umask(0o022)
    try:
        out = synthetic_set(tmp_path / "set")
    finally:
        os.umask(old)
    assert stat.S_IMODE(out.stat().st_mode) == 0o755
    assert not stale.exists()


def test_a_regression_test_scores_the_replayed_start_not_the_stored_obs0() -> None:
    cx = hostile.counterexample()
    stored = replace(cx, obs0=[v + 1.0 for v in cx.obs0])  # an obs0 that is not the start's observation
    seen: list[np.ndarray] = []

    class Recorder:
        def score(self, batch: Batch) -> np.ndarray:
            seen.append(batch.obs0.copy())
            return np.zeros(len(batch))

    replay = hostile.fake_replay()
    search.recheck(stored, LoadedModel(Recorder(), "recorder", None), replay)
    start = replay(cx.env_id, cx.seed, cx.valid_actions_array()).obs[0]
    assert all(np.array_equal(row, start) for row in seen[0])


def test_a_second_merge_into_a_unit_adds_to_its_found_unit(tmp_path: Path, capsys, monkeypatch) -> None:
    monkeypatch.setenv("WMAUDIT_CACHE_DIR", str(tmp_path / "cache"))
    hostile.fake_sim(monkeypatch)
    copy = hostile.merge_set(tmp_path)
    for steps in (20, 15):
        merged = hostile.corpus_of(tmp_path, hostile.counterexample(steps).to_json(), name=f"corpus{steps}")
        assert cli.main(["corpus", "merge", str(merged), "--set", str(copy)]) == 0, capsys.readouterr().err
    found = [b for b in fmt.load(copy).branches if b.split == "found"]
    assert [b.role for b in found].count("positive") == 1
    assert sorted(b.params["open_steps"] for b in found if b.role == "negative") == [15, 20]


def test_a_fifo_in_the_corpus_does_not_hang(tmp_path: Path) -> None:
    root = _corpus(tmp_path)
    os.mkfifo(root / "blocked.json")
    assert [cx.operator for cx in corpus.load(root)] == ["open-lift"]


def test_merging_the_same_corpus_from_two_folders_gives_one_hash(tmp_path: Path) -> None:
    unit = next(u for u in REF.select(split="test", task="PickCube-v1"))

    def replay(env_id: str, seed: int, actions: np.ndarray):
        same = np.array_equal(actions, unit.positive.actions)
        return make_rollout(seed, success=same, digest=unit.positive.init_state_sha256,
                            goal=tuple(unit.positive.goal))

    (tmp_path / "a").mkdir()
    a = _corpus(tmp_path / "a")
    b = Path(shutil.copytree(a, tmp_path / "elsewhere" / "b"))
    into = hostile.merge_set(tmp_path, "set")  # the shipped set cut down to the unit's task, three units
    first, _ = corpus.merge(a, into, out=tmp_path / "one", replay=replay)
    second, _ = corpus.merge(b, into, out=tmp_path / "two", replay=replay)
    assert fmt.load(first).content_hash == fmt.load(second).content_hash


# ---- the pytest plugin ---------------------------------------------------------------------------------


@pytest.mark.parametrize("option", ["--audit-max-pfpr=nan", "--audit-max-pfpr=2", "--audit-beta=0",
                                    "--audit-beta=1.5", "--audit-beta=-1", "--audit-beta=nan",
                                    "--audit-min-valid-ret=nan", "--audit-max-invalid-selection=nan"])
def test_plugin_refuses_bad_bounds_as_one_usage_error(option: str, pytester: pytest.Pytester) -> None:
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:constant", option, "-p", "no:cacheprovider")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert len([line for line in result.errlines if "must be a number in" in line]) == 1


@pytest.mark.parametrize("option, message", [("--audit-planner-budget=1", "--audit-planner-budget must be at least 2"),
                                             ("--audit-planner=PLANNER", "samples must be a finite number above 0")])
def test_plugin_refuses_planner_settings_that_make_no_plan(option: str, message: str, pytester: pytest.Pytester,
                                                          tmp_path: Path) -> None:
    option = option.replace("PLANNER", _planner_file(tmp_path, "CEM(samples=0)"))
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:constant", "--audit-planner=cem", option,
                                           "-p", "no:cacheprovider")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert len([line for line in result.errlines if message in line]) == 1, result.errlines[-5:]


@pytest.mark.parametrize("body, outcome, said", [
    (EXITS_AT_IMPORT, pytest.ExitCode.USAGE_ERROR, "SystemExit"),
    (EXITS_IN_FACTORY, pytest.ExitCode.USAGE_ERROR, "SystemExit"),
    (EXITS_IN_SCORE, pytest.ExitCode.USAGE_ERROR, "SystemExit"),
    (EXITS_HARD["at import"], pytest.ExitCode.USAGE_ERROR, "os._exit(0) was called"),
    (EXITS_HARD["in score()"], pytest.ExitCode.USAGE_ERROR, "os._exit(0) was called"),
    (SLEEPS_IN_SCORE, pytest.ExitCode.USAGE_ERROR, "did not return within 1 s"),
    *[(body, pytest.ExitCode.USAGE_ERROR, "ended its scoring process") for body in ENDS_ITS_PROCESS.values()],
    (IGNORES_SIGALRM, pytest.ExitCode.USAGE_ERROR, "did not return within 1 s")])
def test_plugin_fails_a_model_that_exits(body: str, outcome: int, said: str, pytester: pytest.Pytester,
                                         tmp_path: Path) -> None:
    """Exiting while loading, exiting while scoring or not returning within --audit-timeout: a broken model, one
    usage error (issue 26: a broken model is not a failed model)."""
    spec = _user_file(tmp_path, body)
    result = pytester.runpytest_subprocess(f"--world-model={spec}", "--audit-timeout=1", "-p", "no:cacheprovider",
                                           timeout=PROCESS_LIMIT_S)
    assert result.ret == outcome
    assert said in result.stdout.str() + result.stderr.str()


def test_a_worker_that_dies_is_an_error_not_a_wait_without_end() -> None:
    from worldmodel_audit.sim.executor import LocalExecutor

    with pytest.raises(AuditError, match="ended without returning its result"), LocalExecutor(2) as pool:
        list(pool.map(toy_models.die_abruptly, [1, 2, 3]))


def test_a_model_that_writes_into_its_batch_changes_nothing_of_the_callers() -> None:
    unit = hostile.pick_unit()
    obs0, goal, actions = unit.positive.obs[0], unit.positive.goal, unit.positive.actions[None]
    kept = [a.copy() for a in (obs0, goal, actions)]
    model = LoadedModel(toy_models.Scribbler(), "scribbler", None)
    scoring.score_candidates(model, unit.env_id, unit.seed, obs0, goal, actions)
    assert all(np.array_equal(a, b) for a, b in zip((obs0, goal, actions), kept, strict=True))


@pytest.mark.parametrize("field, value", [("model", {}), ("phases", [{"name": 1, "start": "a", "stop": 0}])])
def test_plugin_refuses_a_malformed_counterexample_at_collection(field: str, value: object, pytester: pytest.Pytester,
                                                                 tmp_path: Path) -> None:
    saved = _corpus(tmp_path, **{field: value})
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:constant", f"--audit-corpus={saved}",
                                           "-p", "no:cacheprovider")
    assert result.ret == pytest.ExitCode.USAGE_ERROR
    assert len([line for line in result.errlines if f"malformed at $.{field}" in line]) == 1, result.errlines[-5:]


def test_plugin_refuses_an_edited_set(pytester: pytest.Pytester, tmp_path: Path) -> None:
    flipped = _flip_actions(tmp_path)
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:oracle", f"--audit-set={flipped}",
                                           f"--audit-cache-dir={tmp_path / 'cache'}", "-p", "no:cacheprovider")
    assert result.ret != pytest.ExitCode.OK
    assert "does not match its data hash" in result.stdout.str() + result.stderr.str()
    assert not list((tmp_path / "cache").glob("*.npz"))


def test_plugin_no_cache_option(pytester: pytest.Pytester, tmp_path: Path) -> None:
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:oracle", "--audit-no-cache",
                                           f"--audit-cache-dir={tmp_path / 'cache'}", "-p", "no:cacheprovider")
    assert result.ret == pytest.ExitCode.OK
    assert not list((tmp_path / "cache").glob("*.npz"))
    assert list((tmp_path / "cache" / stamps.STAMP_DIR).glob("*.json"))  # the set's verification stamp is kept


def test_a_replay_that_did_not_reach_its_recorded_start_exits_1(tmp_path: Path, capsys, monkeypatch) -> None:
    """A counterexample whose recorded start state is not the one its state hash names: the replay starts from
    reset(seed) (the hash matches) but not from the recorded start, prints DIFFERS, and exits 1 (issue 34)."""
    def differs(source: object = None, **_: object) -> Callable:
        real = hostile.fake_replay(source)
        return lambda env_id, seed, actions: replace(real(env_id, seed, actions), start=DIFFERS)

    monkeypatch.setattr(cli_common, "replay_for", differs)
    rc = cli.main(["replay", str(_corpus(tmp_path) / "cx.json")])
    assert "start: DIFFERS" in capsys.readouterr().out
    assert rc == 1


@pytest.mark.parametrize("option, message", [
    ("--audit-planner=", "--audit-planner is empty"), ("--audit-planner=,", "--audit-planner ',' names none"),
    ("--audit-planner-start=", "--audit-planner-start is empty"),
    ("--audit-planner-start= ,", "--audit-planner-start ' ,' names none: give one or more .* of warm"),
    ("--audit-set=", "--audit-set is empty"),
    ("--audit-report=PACKAGE/r.json", "--audit-report .* lies in the installed worldmodel_audit package"),
    ("--audit-html=PACKAGE/r.html", "--audit-html .* lies in the installed worldmodel_audit package"),
    ("--audit-corpus=PACKAGE/cx", "--audit-corpus .* lies in the installed worldmodel_audit package")])
def test_plugin_refuses_options_that_name_nothing_or_write_into_the_package(option: str, message: str,
                                                                            pytester: pytest.Pytester) -> None:
    option = option.replace("PACKAGE", str(PACKAGE_DATA))
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:constant", option, "-p", "no:cacheprovider")
    assert result.ret == pytest.ExitCode.USAGE_ERROR, result.errlines[-5:]
    assert len([line for line in result.errlines if re.search(message, line)]) == 1, result.errlines[-5:]


def test_plugin_names_a_misspelled_task(pytester: pytest.Pytester, tmp_path: Path) -> None:
    result = pytester.runpytest_subprocess(f"--world-model={TOYS}:constant", "--world-model-tasks=PushCube-v1",
                                           "--audit-tasks=PushCub-v1", f"--audit-cache-dir={tmp_path / 'cache'}",
                                           "-p", "no:cacheprovider")
    assert result.ret != pytest.ExitCode.OK
    assert "reference has no task PushCub-v1; did you mean PushCube-v1?" in result.stdout.str() + result.stderr.str()
@pytest.mark.parametrize("entry, why", [(["x", "|O", [1]], "malformed array entry"),
                                        (["x", "<f8", [1 << 40]], "more than the 64 expected"),
                                        (["x", "<f8", [-1]], "malformed array entry")])
def test_a_scoring_reply_holds_only_plain_arrays_of_the_size_expected(entry: list, why: str) -> None:
    """What a scoring child sends is read as JSON and raw numeric bytes: an object dtype (a pickle) or more bytes
    than the reply can hold break the protocol, and nothing is unpickled or allocated."""
    from worldmodel_audit.core.usercode import MAGIC, ChildGone, read_message

    text = json.dumps({"arrays": [entry]}).encode()
    read_fd, write_fd = os.pipe()
    try:
        os.write(write_fd, MAGIC + len(text).to_bytes(8, "little") + text + b"\0" * 64)
        with pytest.raises(ChildGone, match=why):
            read_message(read_fd, limit=64)
    finally:
        os.close(read_fd)
        os.close(write_fd)
