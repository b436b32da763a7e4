"""Every notebook runs clean, with short settings."""

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

# A line each notebook prints when its main result came out (checked below).
EXPECTED_OUTPUT = {
    "00_walk": "walked",
    "01_build_and_simulate": "predictions accepted",
    "02_swap_controllers": "the rewired episode is the benchmark's pss: True",
    "03_batch_benchmark": "rerun: 4 skipped, 0 run",
}
NOTEBOOKS = sorted((Path(__file__).resolve().parents[1] / "notebooks").glob("*.ipynb"))


def test_there_are_notebooks():
    assert NOTEBOOKS


@pytest.mark.parametrize("path", NOTEBOOKS, ids=lambda p: p.stem)
def test_notebook_runs(path, monkeypatch):
    monkeypatch.setenv("PSS_DRAKE_NOTEBOOK_DURATION", "4")
    monkeypatch.setenv("MPLBACKEND", "Agg")
    notebook = nbformat.read(path, as_version=4)
    NotebookClient(
        notebook,
        timeout=300,
        kernel_name="python3",
        resources={"metadata": {"path": str(path.parent)}},
    ).execute()
    outputs = [o for c in notebook.cells if c.cell_type == "code" for o in c.get("outputs", [])]
    assert not [o for o in outputs if o.get("output_type") == "error"]
    text = "".join(o.get("text", "") for o in outputs if o.get("output_type") == "stream")
    assert EXPECTED_OUTPUT.get(path.stem, "") in text
    assert text.strip(), "a notebook should print what it found"
