"""The package's layout is its architecture: wings, and which wing may import which."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# A wing may import, at module level, only wings of a lower rank (and itself). params, threads and output (which
# may use params' errors) are the floor;
# controllers imports only the floor; identify, just above it, may build the controllers' model objects (the
# nonlinear averaged model's equations are written once, in controllers/nonlinear_model.py, and identify tabulates
# and validates them). A lazy import (inside a function) of a higher wing is allowed only into reports (figures and
# pages drawn from result objects, as python-control's plot()).
RANK = {"params": 0, "threads": 0, "output": 0.5, "valve": 1, "rig": 2, "controllers": 2.5, "identify": 3,
        "closedloop": 4, "reports": 5, "export": 6, "cli": 7, "__main__": 8, "__init__": 0}
TOP_LEVEL = {"__init__.py", "__main__.py", "params.py", "output.py", "threads.py"}


def _wing(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "controllers":
        return "controllers"
    if parts[0] != "pwmctl" or len(parts) < 2:
        return None
    return parts[1]


def _imports(path: Path):
    tree = ast.parse(path.read_text())
    top = {id(n) for n in tree.body}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            targets = [node.module] + [f"{node.module}.{a.name}" for a in node.names]
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            continue
        for t in targets:
            w = _wing(t)
            if w in RANK:
                yield w, id(node) in top, node.lineno


def test_top_level_holds_only_the_face():
    modules = {p.name for p in (ROOT / "pwmctl").glob("*.py")}
    assert modules == TOP_LEVEL
    wings = {p.name for p in (ROOT / "pwmctl").iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert wings == {"valve", "rig", "identify", "closedloop", "reports", "export", "cli"}


def test_no_lower_wing_imports_a_higher_one():
    bad = []
    files = list((ROOT / "pwmctl").rglob("*.py")) + list((ROOT / "controllers").rglob("*.py"))
    for path in files:
        module = ".".join(path.relative_to(ROOT).with_suffix("").parts)
        me = _wing(module)
        for wing, at_top, line in _imports(path):
            if wing == me or RANK[wing] < RANK[me]:
                continue
            if not at_top and wing == "reports":
                continue
            bad.append(f"{path.relative_to(ROOT)}:{line} ({me}) imports {wing}{'' if at_top else ' lazily'}")
    assert not bad, "\n".join(sorted(set(bad)))


def test_no_module_is_past_a_screenful_of_screens():
    # About 800 lines at most, unless the module is one thing: the C generator is mostly C templates.
    one_thing = {"pwmctl/export/c.py"}
    files = list((ROOT / "pwmctl").rglob("*.py")) + list((ROOT / "controllers").glob("*.py"))
    long = [f"{p.relative_to(ROOT)}: {n}" for p in files
            if (n := len(p.read_text().splitlines())) > 800 and str(p.relative_to(ROOT)) not in one_thing]
    assert not long, long
