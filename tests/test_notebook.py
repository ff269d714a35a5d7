"""notebooks/quickstart.ipynb runs top to bottom (``VMBRL3_QUICK=1``: its smallest settings), and the committed
file is executed: it shows its outputs and pictures where people read it."""

import re
from pathlib import Path

import pytest

pytestmark = pytest.mark.slow  # the notebook

nbformat = pytest.importorskip("nbformat")
nbclient = pytest.importorskip("nbclient")

NOTEBOOK = Path(__file__).resolve().parent.parent / "notebooks" / "quickstart.ipynb"


def _outputs(notebook):
    return [o for cell in notebook.cells if cell.cell_type == "code" for o in cell.get("outputs", [])]


def _text(outputs) -> str:
    return "".join(o.get("text", "") for o in outputs if o.output_type == "stream")


def _figures(outputs) -> list:
    return [o for o in outputs if o.output_type == "display_data" and "image/png" in o.get("data", {})]


def _imagination_error(text: str) -> tuple[float, float]:
    match = re.search(r"imagined frames: ([\d.]+) of 255 \(random pixels: ([\d.]+)\)", text)
    assert match, text
    return float(match.group(1)), float(match.group(2))


def test_quickstart_notebook_runs(tmp_path, monkeypatch):
    monkeypatch.setenv("VMBRL3_QUICK", "1")
    monkeypatch.setenv("VMBRL3_HOME", str(tmp_path / "home"))  # no checkpoint from the user's cache
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(notebook, timeout=600, kernel_name="python3",
                                     resources={"metadata": {"path": str(tmp_path)}})
    client.execute()
    outputs = _outputs(notebook)
    assert not [o for o in outputs if o.output_type == "error"]
    text = _text(outputs)
    assert "trained for 300 steps" in text and "return " in text and "action:" in text
    assert "success rate" in text and "'is_success'" in text  # Meta-world's success, as SB3 reads it
    assert len(_figures(outputs)) >= 4  # a frame, MAE reconstructions, the imagination strip, the learning curve
    # What the text says about the shipped checkpoint's encoder is what the code prints.
    assert "small preset: 16 tokens of 16x16 pixels per frame" in text
    markdown = "".join(cell.source for cell in notebook.cells if cell.cell_type == "markdown")
    assert "16x16-pixel patches" in markdown and "64x64 frame is 16 tokens" in markdown
    model_error, noise_error = _imagination_error(text)
    assert model_error < noise_error / 3  # the imagined frames are a scene, not noise


def test_committed_notebook_is_executed_and_small():
    assert NOTEBOOK.stat().st_size < 1_500_000
    notebook = nbformat.read(NOTEBOOK, as_version=4)
    code = [cell for cell in notebook.cells if cell.cell_type == "code"]
    assert all(cell.execution_count is not None and cell.outputs for cell in code)
    outputs = _outputs(notebook)
    assert not [o for o in outputs if o.output_type == "error"]
    text = _text(outputs)
    assert "trained for 2000 steps" in text  # the full settings, not the test's quick ones
    assert len(_figures(outputs)) >= 4
    model_error, noise_error = _imagination_error(text)
    assert model_error < noise_error / 3
