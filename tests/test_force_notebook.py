"""The torque-segmentation notebook runs headless and draws its figures."""

import json
import sys
from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

NOTEBOOK = Path(__file__).resolve().parents[1] / "notebooks" / "torque_segmentation.ipynb"
KERNEL = "diffpour-force-test"


@pytest.fixture
def kernel_of_this_python(tmp_path, monkeypatch):
    """A kernel spec that runs ipykernel with the interpreter running the tests (.venv), so
    no other Jupyter installation on the machine can be picked up."""
    spec_dir = tmp_path / "jupyter" / "kernels" / KERNEL
    spec_dir.mkdir(parents=True)
    (spec_dir / "kernel.json").write_text(json.dumps({
        "argv": [sys.executable, "-m", "ipykernel_launcher", "-f", "{connection_file}"],
        "display_name": "diffpour test kernel",
        "language": "python",
    }))
    monkeypatch.setenv("JUPYTER_PATH", str(tmp_path / "jupyter"))
    return KERNEL


def test_notebook_is_stored_without_outputs():
    nb = nbformat.read(NOTEBOOK, as_version=4)
    code = [c for c in nb.cells if c.cell_type == "code"]
    assert len(code) >= 6
    assert all(c.outputs == [] and c.execution_count is None for c in code)


def test_notebook_runs_and_draws_its_figures(tmp_path, monkeypatch, kernel_of_this_python):
    dataset = tmp_path / "notebook_data.zarr"
    monkeypatch.setenv("DIFFPOUR_NOTEBOOK_DATASET", str(dataset))
    monkeypatch.setenv("DIFFPOUR_NOTEBOOK_N_EPISODES", "1")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = NotebookClient(nb, timeout=150, kernel_name=kernel_of_this_python,
                            resources={"metadata": {"path": str(tmp_path)}})
    client.execute()  # raises CellExecutionError on any failing cell
    outputs = [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]
    assert not [o for o in outputs if o.output_type == "error"]
    images = [o for o in outputs if "image/png" in o.get("data", {})]
    # Fig 5.1, Fig 5.2, rho, raw vs residual, held mass
    assert len(images) >= 5
    text = "".join(o.get("text", "") for o in outputs if o.output_type == "stream")
    assert f"dataset {dataset}" in text  # the missing dataset was created
    assert "mean relative error 21.9 %" in text  # Table 5.1
    assert "pour_start" in text and "grasp at step" in text
    assert dataset.exists()
