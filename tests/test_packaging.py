"""The package list in pyproject.toml names every Python package folder (a
non-editable install, as in the Dockerfile, installs only what it names)."""
from __future__ import annotations

import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_every_package_folder_is_installed():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    listed = set(tool["packages"])
    for package, folder in tool["package-dir"].items():
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.parent.relative_to(ROOT / folder)
            name = ".".join([package, *rel.parts])
            assert name in listed, f"{init.parent} holds package {name}, missing from [tool.setuptools] packages"


def _folder(tool: dict, package: str) -> Path:
    """The source folder of ``package``: its package-dir entry, or its parent's plus the rest of the name."""
    top = max((p for p in tool["package-dir"] if package == p or package.startswith(p + ".")), key=len)
    return ROOT / tool["package-dir"][top] / Path(*package[len(top) + 1:].split(".") if package != top else ())


def test_package_data_files_exist():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package, patterns in tool["package-data"].items():
        folder = _folder(tool, package)
        for pattern in patterns:
            assert list(folder.glob(pattern)), f"package data {pattern!r} of {package} matches no file"
