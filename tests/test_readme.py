"""The README's Python snippets and commands name what exists."""

import ast
import re
from pathlib import Path

README = (Path(__file__).resolve().parents[1] / "README.md").read_text()


def _snippets():
    return re.findall(r"```python\n(.*?)```", README, flags=re.S)


def test_every_snippet_parses_and_its_imports_resolve():
    snippets = _snippets()
    assert snippets
    for code in snippets:
        tree = ast.parse(code)
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                module = __import__(node.module, fromlist=["_"])
                for alias in node.names:
                    assert hasattr(module, alias.name), f"README: from {node.module} import {alias.name}"
            elif isinstance(node, ast.Import):
                for alias in node.names:
                    __import__(alias.name)


def test_every_path_the_readme_names_exists():
    root = Path(__file__).resolve().parents[1]
    paths = set(re.findall(r"`((?:pwmctl|controllers|scenarios|benchmarks|tests|tools)/[\w./-]+\.(?:py|toml|json|sh))`",
                           README))
    assert paths
    missing = sorted(p for p in paths if not (root / p).exists())
    assert not missing, missing


def test_the_sensor_dropout_rows_state_the_overshoot_the_run_measures():
    """The README's closed-loop table: the sensor-dropout PI row on the estimate, against a fresh run."""
    from pwmctl.closedloop.runner import run_scenario
    from pwmctl.closedloop.scenario_file import load_scenario

    row = next(line for line in README.splitlines()
               if line.startswith("| sensor-dropout | PI | estimate (flow + pressure) |"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    metrics = run_scenario(load_scenario(Path(__file__).resolve().parents[1] / "scenarios" / "sensor-dropout.toml")
                           ).metrics
    assert cells[4] == f"{metrics['overshoot_pct']:.1f}"
    assert cells[6] == f"{metrics['steady_state_error_pct']:.2f}"
    assert (cells[5] == "") == (metrics["settling_time_s"] is None)
