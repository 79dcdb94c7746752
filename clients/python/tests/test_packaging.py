"""The distribution's metadata matches the repository: license files for the declared
license (the same texts as the repository's), and the server binary shipped in the wheel."""

from __future__ import annotations

import sys
from pathlib import Path

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - Python 3.10
    import tomli as tomllib

PACKAGE = Path(__file__).resolve().parents[1]
ROOT = PACKAGE.parents[1]


def test_license_files_match_the_declared_license():
    project = tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]
    workspace = tomllib.loads((ROOT / "Cargo.toml").read_text())["workspace"]["package"]
    assert project["license"] == workspace["license"] == "MIT OR Apache-2.0"
    assert project["license-files"] == ["LICENSE-MIT", "LICENSE-APACHE"]
    for name in project["license-files"]:
        assert (PACKAGE / name).read_text() == (ROOT / name).read_text(), name
    assert "Permission is hereby granted" in (ROOT / "LICENSE-MIT").read_text()
    assert "Apache License\n" in (ROOT / "LICENSE-APACHE").read_text()


def test_the_package_version_is_the_distributions_and_the_servers():
    import stance

    project = tomllib.loads((PACKAGE / "pyproject.toml").read_text())["project"]
    workspace = tomllib.loads((ROOT / "Cargo.toml").read_text())["workspace"]["package"]
    assert stance.__version__ == project["version"] == workspace["version"]


def test_the_wheel_ships_the_server_under_a_free_name():
    pyproject = tomllib.loads((PACKAGE / "pyproject.toml").read_text())
    assert pyproject["project"]["name"] == "stance-rl"  # "stance" on PyPI is another project
    maturin = pyproject["tool"]["maturin"]
    assert maturin["bindings"] == "bin" and maturin["module-name"] == "stance"
    server = tomllib.loads((PACKAGE / maturin["manifest-path"]).read_text())
    assert [b["name"] for b in server["bin"]] == ["stance"]
