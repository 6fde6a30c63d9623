"""The scenarios and identified models that ship inside the package, by name.

``pwmctl run setpoint-step`` runs a built-in scenario; a scenario's ``[model] builtin = "omara-rig"`` designs on
the shipped model of the rig, so that a scenario file works wherever it is copied. The files are
``pwmctl/data/scenarios/*.toml`` and ``pwmctl/data/scenarios/models/*.json`` (``scenarios/`` in a checkout).
"""

from __future__ import annotations

from pathlib import Path

from pwmctl.params import ParameterError

DATA = Path(__file__).resolve().parents[1] / "data" / "scenarios"


def builtin_scenarios() -> list[str]:
    """Names of the shipped scenarios (file stems), sorted."""
    return sorted(p.stem for p in DATA.glob("*.toml"))


def builtin_models() -> list[str]:
    """Names of the shipped identified models (file stems), sorted."""
    return sorted(p.stem for p in (DATA / "models").glob("*.json"))


def builtin_scenario(name: str) -> Path:
    """Path of the shipped scenario ``name``; a ParameterError lists the names if there is none."""
    path = DATA / f"{name}.toml"
    if not isinstance(name, str) or "/" in name or not path.is_file():
        raise ParameterError(f"scenario {name!r} is not a file or a built-in scenario; built-in: "
                             + ", ".join(builtin_scenarios()))
    return path


def builtin_model(name: str) -> Path:
    """Path of the shipped model ``name``; a ParameterError lists the names if there is none."""
    path = DATA / "models" / f"{name}.json"
    if not isinstance(name, str) or "/" in name or not path.is_file():
        raise ParameterError(f"model {name!r} is not a built-in model; built-in: " + ", ".join(builtin_models()))
    return path
