"""Regenerate the README's images: a rendered GIF of one reference unit and a screenshot of an HTML report.

    .venv/bin/python docs/make_assets.py        # needs the simulator and chromium (scripts/setup.sh --with-browser)
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

DOCS = Path(__file__).resolve().parent
UNIT, OPERATOR = "StackCube-v1-seed0004", "no-release-stack"
MODEL = "reference:rssm-lite-success-only"


def wmaudit(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", *args], check=True)


def screenshot(page_path: Path, out: Path, height: int = 1700) -> None:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1150, "height": height})
        page.goto(page_path.as_uri(), wait_until="load")
        page.screenshot(path=str(out))
        browser.close()


def main() -> None:
    wmaudit("render", UNIT, "--branch", OPERATOR, "--width", "256", "--stride", "2", "--fps", "8",
            "--out", str(DOCS / f"{UNIT}-{OPERATOR}.gif"))
    with tempfile.TemporaryDirectory() as tmp:
        page = Path(tmp) / "report.html"
        subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", "audit", "--world-model", MODEL, "--html",
                        str(page), "--corpus", str(Path(tmp) / "none")], check=False)
        screenshot(page, DOCS / "report-screenshot.png")
        shutil.copy(page, DOCS / "example-report.html")


if __name__ == "__main__":
    main()
