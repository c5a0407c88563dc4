"""The tutorial notebook (docs/tutorial.ipynb) runs from top to bottom as shipped."""

from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "docs" / "tutorial.ipynb"


@pytest.fixture(scope="module")
def executed():
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    nbformat.validate(nb)
    # a cell that raises fails the run (CellExecutionError names the cell and the error)
    nbclient.NotebookClient(nb, timeout=300, kernel_name="python3",
                            resources={"metadata": {"path": str(ROOT)}}).execute()
    return nb


def _outputs(nb):
    return [o for c in nb.cells if c.cell_type == "code" for o in c.outputs]


def _text(nb) -> str:
    parts = []
    for o in _outputs(nb):
        parts.append(o.get("text", "") if o.output_type == "stream"
                     else o.get("data", {}).get("text/plain", ""))
    return "\n".join(parts)


def test_the_notebook_covers_the_five_steps():
    text = NOTEBOOK.read_text()
    for call in ("ocbounce.solve(", "ocbounce.compare(", "ocbounce.simulate(",
                 "with_cost_term(", "fit_noise("):
        assert call in text, call


@pytest.mark.slow  # a kernel start and every step of the tutorial: about 15 s
def test_the_tutorial_runs_and_shows_its_results(executed):
    outputs = _outputs(executed)
    assert not [o for o in outputs if o.output_type == "error"]
    text = _text(executed)
    assert "T* = " in text and "from the last impact" in text
    assert "agree - " in text  # the comparison's verdict and reason
    assert "<Trial completed: g=9.81 m/s^2, 30 impacts" in text
    assert "refused: backend 'lqg'" in text  # the constraint, refused by name
    assert "n_vel" in text  # the fit's table
    figures = [o for o in outputs if "image/png" in o.get("data", {})]
    assert len(figures) == 2  # the comparison and the trial, drawn inline


def test_the_shipped_notebook_has_no_outputs():
    """Shipped clean: the outputs are those of the reader's run, not stale ones."""
    import json

    nb = json.loads(NOTEBOOK.read_text())
    assert all(not c.get("outputs") and c.get("execution_count") is None
               for c in nb["cells"] if c["cell_type"] == "code")


def test_the_site_shows_the_notebook(executed, tmp_path):
    # the build hook renders the notebook's cells, and the outputs of an executed one
    import importlib.util

    import nbformat

    spec = importlib.util.spec_from_file_location("notebook_page",
                                                  ROOT / "docs" / "_ext" / "notebook_page.py")
    hook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(hook)
    assert hook.render(NOTEBOOK).count("```python") >= 10  # the shipped one: its code
    ran = tmp_path / "ran.ipynb"
    nbformat.write(executed, ran)
    page = hook.render(ran)
    assert page.count("data:image/png;base64,") == 2  # the comparison and trial figures
    assert "<table" in page and "T* = " in page  # a DataFrame and a printed result
