"""Print `name[extras]==v` for every `name[extras]>=v` in pyproject.toml's dependencies and extras.

.ci/floors installs exactly these pins, all together, so every declared floor is tested; a requirement
without a `>=` floor, or a package with two different floors, is an error (exit 1, one line).
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

FLOOR = re.compile(r"([A-Za-z0-9_.-]+(?:\[[^\]]*\])?)\s*>=\s*([0-9][^,;\s]*)\s*(?:,[^;]*)?")


def floors(pyproject: Path) -> dict[str, str]:
    project = tomllib.loads(pyproject.read_text())["project"]
    extras = project.get("optional-dependencies", {})
    out: dict[str, str] = {}
    for requirement in project["dependencies"] + [r for extra in extras.values() for r in extra]:
        match = FLOOR.fullmatch(requirement.strip())
        if not match:
            raise SystemExit(f".ci/floors: {requirement!r} declares no `>=` floor")
        name, version = match.groups()
        if out.setdefault(name, version) != version:
            raise SystemExit(f".ci/floors: {name} has two floors, {out[name]} and {version}")
    return out


if __name__ == "__main__":
    root = Path(__file__).resolve().parent.parent
    print("\n".join(f"{name}=={version}" for name, version in floors(root / "pyproject.toml").items()))
