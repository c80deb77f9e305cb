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


def test_package_data_files_exist():
    tool = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]
    for package, patterns in tool["package-data"].items():
        folder = ROOT / tool["package-dir"][package]
        for pattern in patterns:
            assert list(folder.glob(pattern)), f"package data {pattern!r} of {package} matches no file"
