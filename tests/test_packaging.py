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


def test_a_wheel_builds_out_of_tree_and_writes_nothing_into_the_checkout(tmp_path):
    """README "Installing from a read-only checkout": with DIST_EXTRA_CONFIG pointing setuptools' build and
    egg-info folders elsewhere, a non-editable build leaves the source tree as it was, and the wheel is whole."""
    import os
    import subprocess
    import sys
    import zipfile

    src = tmp_path / "src"
    files = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout.split(b"\0")
    for f in filter(None, files):
        rel = f.decode()
        if not (ROOT / rel).is_file():  # deleted in the working tree
            continue
        (src / rel).parent.mkdir(parents=True, exist_ok=True)
        (src / rel).write_bytes((ROOT / rel).read_bytes())
    before = sorted(p.relative_to(src) for p in src.rglob("*"))
    build = tmp_path / "build"
    build.mkdir()
    cfg = tmp_path / "out-of-tree.cfg"
    cfg.write_text(f"[egg_info]\negg_base = {build}\n[build]\nbuild_base = {build / 'build'}\n")
    wheels = tmp_path / "wheels"
    r = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w", str(wheels),
                        str(src)], env=dict(os.environ, DIST_EXTRA_CONFIG=str(cfg)), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    assert sorted(p.relative_to(src) for p in src.rglob("*")) == before  # no build/, no *.egg-info
    (wheel,) = wheels.glob("clearance-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert any(n.startswith("clearance/server/native/_native") and n.endswith(".so") for n in names)
    assert "clearance/server/scenes/paper.toml" in names and "clearance/server/ops/configs/secure/server.json5" in names
