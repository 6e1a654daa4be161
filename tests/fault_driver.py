"""Runs `wmaudit ARGS` on the stand-in simulator (`hostile.fake_replay`), for the writer tests, in one of these ways:

  python fault_driver.py plain -- ARGS           as it is
  python fault_driver.py kill-at-swap -- ARGS    SIGKILLed at the rename that puts a new set in place of an old one
  python fault_driver.py pause DIR -- ARGS       before a merge writes: touches DIR/ready-PID, waits for DIR/go
  python fault_driver.py max-bytes N -- ARGS     no file it writes may grow past N bytes (EFBIG, as on a full disk)
"""

from __future__ import annotations

import os
import resource
import signal
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import hostile

from worldmodel_audit import cli
from worldmodel_audit.cli import common as cli_common
from worldmodel_audit.planning import attack
from worldmodel_audit.store import merge as corpus_merge


def kill_at_swap() -> None:
    real = os.replace

    def replace(src: str | os.PathLike, dst: str | os.PathLike) -> None:
        if ".tmp-" in Path(src).name and Path(dst).exists() is False and any(
                p.name.startswith(f".{Path(dst).name}.old-") for p in Path(dst).parent.iterdir()):
            os.kill(os.getpid(), signal.SIGKILL)  # the old set is renamed away, the new one not yet in place
        real(src, dst)

    os.replace = replace


def pause(folder: Path) -> None:
    real = corpus_merge.extend

    def extend(*args: object, **kwargs: object) -> object:
        (folder / f"ready-{os.getpid()}").touch()
        while not (folder / "go").exists():  # the test releases it once both writers got this far (or one quit)
            time.sleep(0.05)
        return real(*args, **kwargs)

    corpus_merge.extend = extend


def main(argv: list[str]) -> int:
    split = argv.index("--")
    how, options, args = argv[0], argv[1:split], argv[split + 1:]
    for module in (cli_common, attack, corpus_merge):
        module.replay_for = hostile.fake_replay
    if how == "kill-at-swap":
        kill_at_swap()
    elif how == "pause":
        pause(Path(options[0]))
    elif how == "max-bytes":
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG instead
        resource.setrlimit(resource.RLIMIT_FSIZE, (int(options[0]), resource.RLIM_INFINITY))
    return cli.main(args)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
