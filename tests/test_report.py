"""The HTML report: self-contained content, and a real headless browser (Debian's chromium) that loads it."""

from __future__ import annotations

import io
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import toy_models
from conftest import requires_sim

from worldmodel_audit import search
from worldmodel_audit.dataset import format as fmt
from worldmodel_audit.evaluation import audit
from worldmodel_audit.models.protocol import LoadedModel
from worldmodel_audit.models.scoring import score_audit_set
from worldmodel_audit.present import render, report
from worldmodel_audit.store import corpus

TOYS = Path(__file__).with_name("toy_models.py")
CHROMIUM = shutil.which("chromium")
pytest_plugins = ["pytester"]


def _result(model: object, spec: str) -> audit.AuditResult:
    aset = fmt.load(fmt.REFERENCE_SET, verify=False)
    loaded = LoadedModel(model, spec, spec)
    return audit.evaluate(loaded, aset, score_audit_set(loaded, aset))


def test_report_is_self_contained_and_says_what_failed() -> None:
    page = report.html_report(_result(toy_models.Constant(), "toy-constant"), render=False)
    assert page.startswith("<!DOCTYPE html>") and "</html>" in page
    assert not re.search(r"""(src|href)=["']?(https?:)?//""", page)  # nothing fetched from a network
    assert "<script" not in page
    assert 'id="table1"' in page and "FAIL: pFPR@95%ValTPR = 1.000" in page
    assert page.count('class="wm-figure"') == 3  # breakdown, scores, gaps; filmstrips need rendering
    assert "How to read this report" in page and "No search counterexamples" in page
    good = report.html_report(_result(toy_models.LabelOracle(), "toy-oracle"), render=False)
    assert "PASS: every bound holds" in good


def test_rendering_the_report_shows_progress_per_filmstrip(monkeypatch: pytest.MonkeyPatch,
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    def fake_clips(env_id, seed, branches, at, backend, progress=None, control_mode=None):  # blank frames
        assert progress is False  # one bar for the whole report, none per filmstrip
        assert control_mode is None  # the shipped set: each task's own control mode
        return [render.Clip(label, np.zeros((len(at), 64, 64, 3), np.uint8), tuple(at), False) for label, _ in branches]

    monkeypatch.setattr(render, "render_clips", fake_clips)
    result = _result(toy_models.Constant(), "toy-constant")
    page = report.html_report(result, render=True, progress=True)
    assert report.filmstrip_count(result) == 3 and page.count('id="fig-worst-') == 3
    err = capsys.readouterr().err
    assert "report filmstrips" in err and "3/3" in err


def _non_background_fraction(png: bytes) -> float:
    from PIL import Image

    pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    return float(np.mean(np.abs(pixels - pixels[0, 0]).sum(-1) > 30))


@requires_sim
@pytest.mark.sim
@pytest.mark.slow
@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (scripts/setup.sh --with-browser)")
def test_report_opens_in_a_headless_browser_with_every_figure_drawn(pytester: pytest.Pytester) -> None:
    from playwright.sync_api import sync_playwright

    ref = fmt.load(fmt.REFERENCE_SET, verify=False)
    planted = toy_models.PlantedGripperBlindSpot
    model = LoadedModel(planted(), "planted", planted.content_hash)  # the run's model: its counterexample is listed

    def fake(env_id, seed, actions):  # a stand-in verdict; the report replays and renders for real
        from conftest import make_rollout

        unit = next(u for u in ref.select(task=env_id) if u.seed == seed)
        return make_rollout(seed, success=False, digest=unit.positive.init_state_sha256,
                            goal=tuple(unit.positive.goal))

    found = search.search(model, ref, search.SearchConfig("open-lift", task="PickCube-v1", budget=10),
                          replay=fake).shrunk
    corpus.save(corpus.from_evaluation(found, model, ref), pytester.path / "corpus")
    run = pytester.runpytest_subprocess(f"--world-model={TOYS}:planted", "-p", "no:cacheprovider", "-k", "pfpr",
                                        "--audit-corpus", "corpus", "--audit-html", "report.html")
    page_path = pytester.path / "report.html"
    assert page_path.is_file(), run.stdout.str()[-2000:]

    problems: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1150, "height": 900})
        page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in (
            "error", "warning") else None)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
        page.goto(page_path.as_uri(), wait_until="load")
        figures = page.locator("figure.wm-figure")
        ids = [figures.nth(i).get_attribute("id") for i in range(figures.count())]
        assert {"fig-breakdown", "fig-scores", "fig-gaps", "fig-worst-0", "fig-cx-0"} <= set(ids), ids
        for i, fig_id in enumerate(ids):
            img = figures.nth(i).locator("img")
            assert img.evaluate("el => el.complete && el.naturalWidth > 0"), fig_id
            box = img.bounding_box()
            assert box and box["width"] > 100 and box["height"] > 100, (fig_id, box)
            drawn = _non_background_fraction(img.screenshot())
            assert drawn > 0.05, (fig_id, drawn)
        assert page.locator("#table1 td.fail").count() >= 1
        browser.close()
    assert problems == []
