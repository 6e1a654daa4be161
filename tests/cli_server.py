"""A fork server for the tests' `wmaudit` command lines: one process imports the CLI, torch and ManiSkill once, then
runs each command line in a forked child of its own, as `python -m worldmodel_audit.cli ARGS` would: its own working
directory, environment, stdin and output files, `main`'s exit code, a traceback and exit 1 for an uncaught
exception, and the atexit handlers at its end. Only the 5-6 s of interpreter, torch
and ManiSkill start-up is paid once per test process instead of once per command line.

Tests whose subject is a fresh interpreter (what the CLI imports, how it starts) run a real process instead.
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

SERVER = r"""
import importlib, json, os, sys
import worldmodel_audit.cli
from worldmodel_audit.cli.app import main
for name in ("worldmodel_audit.sim.simulator", "worldmodel_audit.dataset.build", "worldmodel_audit.dataset.verify",
             "worldmodel_audit.models.scoring", "worldmodel_audit.planning.attack"):
    importlib.import_module(name)
try:
    importlib.import_module("worldmodel_audit.sim.simulator")._maniskill()  # where the simulator is installed
except Exception:
    pass
ARGV0 = os.path.join(os.path.dirname(worldmodel_audit.cli.__file__), "__main__.py")
XDG = os.environ.get("XDG_RUNTIME_DIR")  # the one SAPIEN's loader was given at the import
replies = os.fdopen(os.dup(1), "w")


def run(job):
    # main's exit code as the interpreter's exit would give it, after the atexit handlers (what is left out is the
    # module teardown of a process holding torch and ManiSkill: a second or more)
    try:
        exec(job["prelude"], {})
        code = main(job["args"])
    except SystemExit as exc:
        code = exc.code
    except BaseException:
        sys.excepthook(*sys.exc_info())
        code = 1
    if code is not None and not isinstance(code, int):
        print(code, file=sys.stderr)
        code = 1
    import atexit
    atexit._run_exitfuncs()
    sys.stdout.flush(), sys.stderr.flush()
    return code or 0
for line in sys.stdin:
    job = json.loads(line)
    sys.stdout.flush(), sys.stderr.flush()
    pid = os.fork()
    if pid == 0:  # the command line's own process from here on; it never returns to the loop
        replies.close()
        for fd, path, flags in ((0, job["stdin"], os.O_RDONLY), (1, job["stdout"], os.O_WRONLY),
                                (2, job["stderr"], os.O_WRONLY)):
            os.dup2(os.open(path, flags), fd)
        os.chdir(job["cwd"])
        os.environ.clear()
        os.environ.update(job["env"])
        if XDG and "XDG_RUNTIME_DIR" not in os.environ:
            os.environ["XDG_RUNTIME_DIR"] = XDG
        sys.argv = [ARGV0, *job["args"]]
        os._exit(run(job))
    replies.write(json.dumps({"pid": pid}) + "\n")
    replies.flush()
    replies.write(json.dumps({"status": os.waitstatus_to_exitcode(os.waitpid(pid, 0)[1])}) + "\n")
    replies.flush()
"""


class CliServer:
    """The fork server of one test process, started on first use; `run` is `subprocess.run` of one command line."""

    def __init__(self, env: Mapping[str, str]):
        self._env = dict(env)
        self._proc: subprocess.Popen | None = None

    def _server(self) -> subprocess.Popen:
        if self._proc is None or self._proc.poll() is not None:
            self._proc = subprocess.Popen([sys.executable, "-c", SERVER], stdin=subprocess.PIPE,
                                          stdout=subprocess.PIPE, text=True, env=self._env)
        return self._proc

    def start(self, args: Sequence[str], cwd: str | os.PathLike | None = None, env: Mapping[str, str] | None = None,
              prelude: str = "", files: tuple[str, str, str] = (os.devnull, os.devnull, os.devnull)) -> int:
        """Fork a child running `args`; its pid. `files`: its stdin, stdout and stderr paths."""
        server = self._server()
        job = {"args": [str(a) for a in args], "cwd": str(Path(cwd or os.getcwd()).resolve()),
               "env": dict(self._env if env is None else env), "prelude": prelude,
               "stdin": files[0], "stdout": files[1], "stderr": files[2]}
        server.stdin.write(json.dumps(job) + "\n")
        server.stdin.flush()
        return int(self._reply(None)["pid"])

    def wait(self, pid: int, timeout: float | None = None) -> int:
        """The child's exit code (negative: the signal that ended it); on `timeout`, it is killed first."""
        try:
            return int(self._reply(timeout)["status"])
        except subprocess.TimeoutExpired:
            os.kill(pid, signal.SIGKILL)
            self._reply(None)
            raise

    def run(self, args: Sequence[str], timeout: float | None = None, cwd: str | os.PathLike | None = None,
            env: Mapping[str, str] | None = None, input: str | None = None,
            prelude: str = "") -> subprocess.CompletedProcess:
        """`subprocess.run([python, -m, worldmodel_audit.cli, *args], capture_output=True, text=True, ...)`."""
        with tempfile.TemporaryDirectory(prefix="wmaudit-cli-") as tmp:
            stdin, stdout, stderr = (str(Path(tmp) / name) for name in ("in", "out", "err"))
            Path(stdin).write_text(input or "")
            Path(stdout).touch(), Path(stderr).touch()
            pid = self.start(args, cwd, env, prelude, (stdin, stdout, stderr))
            try:
                code = self.wait(pid, timeout)
            except subprocess.TimeoutExpired as exc:
                raise subprocess.TimeoutExpired(["wmaudit", *args], timeout or 0.0, Path(stdout).read_text(),
                                                Path(stderr).read_text()) from exc
            return subprocess.CompletedProcess(["wmaudit", *args], code, Path(stdout).read_text(),
                                               Path(stderr).read_text())

    def _reply(self, timeout: float | None) -> dict:
        server = self._server()
        ready, _, _ = select.select([server.stdout], [], [], timeout)
        if not ready:
            raise subprocess.TimeoutExpired("wmaudit", timeout or 0.0)
        line = server.stdout.readline()
        if not line:
            raise RuntimeError(f"the CLI fork server ended (exit {server.wait()})")
        return json.loads(line)

    def close(self) -> None:
        if self._proc is not None and self._proc.poll() is None:
            self._proc.stdin.close()
            self._proc.wait()
