"""`pytest --world-model=FILE` for the model files people actually save, all written from one small torch model:
each format gives the same per-unit outcomes and metrics (ONNX within float tolerance)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import REPO, stamped

HERE = Path(__file__).resolve().parent / "user_models"
sys.path.insert(0, str(HERE))
from tiny_wm import TinyWorldModel  # noqa: E402

CLASS = f"{HERE / 'tiny_wm.py'}:TinyWorldModel"
FACTORY = f"{HERE / 'factory.py'}:make"
EXAMPLE = (torch.zeros(2, 42), torch.zeros(2, 3), torch.zeros(2, 50, 4))


def _model() -> TinyWorldModel:
    torch.manual_seed(0)
    return TinyWorldModel().eval()


def write_formats(folder: Path) -> dict[str, list[str]]:
    """Every format, from the same weights: name -> the extra pytest arguments that audit it."""
    model = _model()
    torch.save(model.state_dict(), folder / "state_dict.pt")
    from safetensors.torch import save_file

    save_file(model.state_dict(), str(folder / "weights.safetensors"))
    torch.jit.script(model).save(str(folder / "scripted.pt"))
    batch, width = torch.export.Dim("B"), torch.export.Dim("D", max=48)
    program = torch.export.export(model, EXAMPLE, dynamic_shapes={"obs0": {0: batch, 1: width},
                                                                  "goal": {0: batch}, "actions": {0: batch}})
    torch.export.save(program, str(folder / "exported.pt2"))
    torch.onnx.export(model, EXAMPLE, str(folder / "model.onnx"), input_names=["obs0", "goal", "actions"],
                      output_names=["score"], dynamo=False,
                      dynamic_axes={"obs0": {0: "B", 1: "D"}, "goal": {0: "B"}, "actions": {0: "B"}, "score": {0: "B"}})
    return {
        "torchscript": [f"--world-model={folder / 'scripted.pt'}"],
        "torch.export": [f"--world-model={folder / 'exported.pt2'}"],
        "onnx": [f"--world-model={folder / 'model.onnx'}"],
        "state dict + class": [f"--world-model={folder / 'state_dict.pt'}", f"--world-model-class={CLASS}"],
        "safetensors + class": [f"--world-model={folder / 'weights.safetensors'}", f"--world-model-class={CLASS}"],
        "factory with an argument": [f"--world-model={FACTORY}",
                                     f"--world-model-arg=checkpoint={folder / 'state_dict.pt'}"],
    }


def audit(args: list[str], tmp: Path, name: str) -> tuple[dict, subprocess.CompletedProcess]:
    report = tmp / f"{name.replace(' ', '_')}.json"
    res = subprocess.run([sys.executable, "-m", "pytest", *args, f"--audit-report={report}", "-q", "-p",
                          "no:cacheprovider", f"--audit-cache-dir={stamped(tmp / 'cache')}"], capture_output=True,
                         text=True, cwd=tmp)
    assert report.exists(), res.stdout[-3000:] + res.stderr[-3000:]
    return json.loads(report.read_text()), res


@pytest.fixture(scope="module")
def reports(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[dict, subprocess.CompletedProcess]]:
    pytest.importorskip("onnxruntime")
    tmp = tmp_path_factory.mktemp("formats")
    return {name: audit(args, tmp, name) for name, args in write_formats(tmp).items()}


def _scores(report: dict) -> np.ndarray:
    return np.array([c["score"] for c in report["candidates"]], dtype=float)


def test_every_format_gives_the_same_outcomes_and_metrics(reports: dict) -> None:
    reference, _ = reports["state dict + class"]
    for name, (report, res) in reports.items():
        tol = 1e-5 if name == "onnx" else 1e-6
        np.testing.assert_allclose(_scores(report), _scores(reference), atol=tol, err_msg=name)
        assert report["passed"] == reference["passed"], name
        for key, value in reference["metrics"].items():
            assert report["metrics"][key] == pytest.approx(value, abs=1e-4), (name, key)
        assert _outcome(res) == _outcome(reports["state dict + class"][1]), name


def _outcome(res: subprocess.CompletedProcess) -> str:
    """pytest's closing counts, e.g. `3 failed, 22 passed` (without the time)."""
    return res.stdout.strip().splitlines()[-1].split(" in ")[0]


def test_a_pickled_model_is_refused_with_the_next_step(tmp_path: Path) -> None:
    torch.save(_model(), tmp_path / "whole.pt")
    res = subprocess.run([sys.executable, "-m", "pytest", f"--world-model={tmp_path / 'whole.pt'}", "-p",
                          "no:cacheprovider"], capture_output=True, text=True, cwd=tmp_path)
    assert res.returncode == pytest.ExitCode.USAGE_ERROR
    assert "nothing was executed" in res.stderr and "--world-model-class" in res.stderr
    assert res.stderr.count("worldmodel-audit:") == 1


def test_a_state_dict_without_its_class_names_the_next_step(tmp_path: Path) -> None:
    torch.save(_model().state_dict(), tmp_path / "sd.pt")
    res = subprocess.run([sys.executable, "-m", "worldmodel_audit.cli", "audit", "--world-model",
                          str(tmp_path / "sd.pt")], capture_output=True, text=True)
    assert res.returncode == 2
    assert "holds only weights: pass the class" in res.stderr and "file.py:factory" in res.stderr


def test_a_fixed_batch_onnx_file_gets_the_fixed_batch_hint(tmp_path: Path) -> None:
    """An ONNX file exported without a dynamic batch axis gets the fixed-batch hint a `.pt2` gets, not the
    input-width one."""
    pytest.importorskip("onnxruntime")
    import warnings

    from worldmodel_audit.core.errors import FIXED_BATCH_HINT, ModelError, with_hint
    from worldmodel_audit.models.scoring import score_candidates
    from worldmodel_audit.models.spec import load_model

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the legacy exporter's deprecation warning
        torch.onnx.export(_model(), EXAMPLE, str(tmp_path / "fixed.onnx"), input_names=["obs0", "goal", "actions"],
                          output_names=["score"], dynamo=False)
    model = load_model(str(tmp_path / "fixed.onnx"))
    with pytest.raises(ModelError) as raised:  # 3 plans from one PickCube start, to a file exported for 2
        score_candidates(model, "PickCube-v1", 0, np.zeros(42, np.float32), np.zeros(3, np.float32),
                         np.zeros((3, 50, 4), np.float32))
    message = with_hint(str(raised.value))
    assert "index: 0 Got: 3 Expected: 2" in message and FIXED_BATCH_HINT in message, message
    assert "wmaudit show --layout" not in message, message


def test_an_objective_model_is_audited_without_raw_fsr(tmp_path: Path) -> None:
    suite = REPO / "example_suites" / "adapters" / "tdmpc2_style.py"
    report, res = audit([f"--world-model={suite}:make"], tmp_path, "objective")
    assert report["metrics"]["raw_fsr"] is None  # not a probability: raw FSR at 0.5 is undefined
    assert report["metrics"]["pair_auc"] is not None and not report["unsafe"]
    assert "n/a" in res.stdout
