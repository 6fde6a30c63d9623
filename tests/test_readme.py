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
