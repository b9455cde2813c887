"""The service's dependency floors: versions with the security fixes it relies on.

``pyproject.toml`` must not allow a Starlette without ``max_part_size`` and
the fix of CVE-2024-47874 (0.40.0), a FastAPI that allows such a Starlette
(before 0.115.3), or a python-multipart without the fix of CVE-2024-53981
(0.0.18); and what is installed must satisfy the floors.
"""

from __future__ import annotations

import re
import tomllib
from importlib import metadata
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

#: package → the lowest version with the fixes
FLOORS = {"starlette": (0, 40, 0), "fastapi": (0, 115, 3), "python-multipart": (0, 0, 18)}


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in re.findall(r"\d+", text)[:3])


def _floors_in_pyproject() -> dict[str, tuple[int, ...]]:
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())
    out = {}
    for requirement in data["project"]["optional-dependencies"]["server"]:
        match = re.fullmatch(r"([A-Za-z0-9_.-]+)\s*>=\s*([0-9.]+)", requirement.strip())
        if match:
            out[match.group(1).lower()] = _version(match.group(2))
    return out


@pytest.mark.parametrize("name", sorted(FLOORS))
def test_server_dependency_floors_have_the_fixes(name: str) -> None:
    floors = _floors_in_pyproject()
    assert name in floors, f"{name} has no lower bound in pyproject.toml"
    assert floors[name] >= FLOORS[name], (name, floors[name])
    assert _version(metadata.version(name)) >= FLOORS[name]
