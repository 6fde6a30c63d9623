"""The example notebooks (examples/*.ipynb) run from top to bottom without an error (issue 18, item 3).

Each is executed in a fresh kernel by nbclient, in the examples folder, as a user would run it; a cell that raises
(and the notebooks assert what they show: the thesis's QL/QP at Fig. 3.3, the tuned Ms, C against Python, the
co-simulation against the loop) fails the test with the cell's error.
"""

from __future__ import annotations

from pathlib import Path

import nbformat
import pytest
from nbclient import NotebookClient

EXAMPLES = Path(__file__).parents[1] / "examples"
NOTEBOOKS = sorted(EXAMPLES.glob("*.ipynb"))
WORKFLOWS = ("thesis-maps", "identify-and-design", "mpc-and-estimator", "monte-carlo", "export-and-check-c")


def test_every_workflow_has_its_notebook_and_the_readme_links_it():
    names = [p.stem for p in NOTEBOOKS]
    readme = (EXAMPLES.parent / "README.md").read_text()
    for workflow in WORKFLOWS:
        match = [n for n in names if n.endswith(workflow)]
        assert len(match) == 1, workflow
        assert f"examples/{match[0]}.ipynb" in readme, match[0]


@pytest.mark.parametrize("path", NOTEBOOKS, ids=[p.stem for p in NOTEBOOKS])
def test_the_notebook_runs_without_an_error(path):
    nb = nbformat.read(path, as_version=4)
    assert not any(cell.get("outputs") for cell in nb.cells if cell.cell_type == "code"), "stored without outputs"
    assert sum(cell.cell_type == "markdown" for cell in nb.cells) >= 2, "explained"
    NotebookClient(nb, timeout=600, kernel_name="python3", resources={"metadata": {"path": str(EXAMPLES)}}).execute()
    errors = [o for cell in nb.cells for o in cell.get("outputs", []) if o.get("output_type") == "error"]
    assert not errors
    assert any(o.get("output_type") == "display_data" for cell in nb.cells for o in cell.get("outputs", [])), \
        "draws its figures"
