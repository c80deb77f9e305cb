"""The documentation site builds with ``mkdocs build --strict`` (a broken link, a missing anchor or page, a
docstring mkdocstrings cannot read fails it), its API pages list the public classes, and its CLI reference holds
every command and flag of the parsers."""
from __future__ import annotations

import argparse
import html
import inspect
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from docs.readme_blocks import ROOT

pytest.importorskip("mkdocs", reason="the site's tools are in the [docs] extra: pip install -e '.[docs]'")
pytest.importorskip("material", reason="the site's tools are in the [docs] extra: pip install -e '.[docs]'")
pytest.importorskip("mkdocstrings", reason="the site's tools are in the [docs] extra: pip install -e '.[docs]'")
pytestmark = pytest.mark.slow  # one build of the site for the module, 10-30 s


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    """The site built once for the module's tests (10-30 s: mkdocstrings reads the sources, the CLI reference
    imports every command's module)."""
    out = tmp_path_factory.mktemp("site")
    env = {k: v for k, v in os.environ.items() if not k.startswith("CLEARANCE_")}
    env["NO_MKDOCS_2_WARNING"] = "1"  # Material's notice about MkDocs 2, printed on every build
    r = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, f"mkdocs build --strict failed:\n{r.stdout[-3000:]}\n{r.stderr[-5000:]}"
    return out


def page_text(site: Path, page: str) -> str:
    """The page's text, tags removed (code highlighting wraps every token in one)."""
    return html.unescape(re.sub(r"<[^>]+>", "", (site / page / "index.html").read_text()))


def page_ids(site: Path, page: str) -> set[str]:
    return set(re.findall(r'id="([^"]+)"', (site / page / "index.html").read_text()))


def test_the_site_builds_strictly_with_every_page(site):
    for page in ("getting-started", "robots", "sensors", "server", "protocol", "engine", "controller", "experiment",
                 "ros2", "view", "reliability", "benchmarks", "cli", "api/client", "api/messages", "api/law",
                 "api/engine", "development", "changelog"):
        assert (site / page / "index.html").exists(), f"no page {page}"
    assert not any("_pending" in p.parts or "_hooks" in p.parts for p in site.rglob("*")), "drafts are not built"
    assert (site / "view.png").exists()


def test_the_getting_started_page_includes_the_readmes_quick_start(site):
    text = page_text(site, "getting-started")
    assert "clearance serve --urdf server/scenes/iiwa14/iiwa14.urdf --environment scan.ply" in text
    assert "--8<--" not in text


def _public_classes(module) -> list[str]:
    return [n for n, v in vars(module).items()
            if inspect.isclass(v) and v.__module__ == module.__name__ and not n.startswith("_")]


def test_the_api_pages_list_the_public_classes(site):
    from clearance.client import client, errors
    from clearance.controller import law
    from clearance.proto import control, messages
    from clearance.server.engine import distance_engine

    expect = {
        "api/client": [f"clearance.client.client.{n}" for n in _public_classes(client)]
        + [f"clearance.client.errors.{n}" for n in errors.__all__],
        "api/messages": [f"clearance.proto.messages.{n}" for n in _public_classes(messages)],
        "api/control": [f"clearance.proto.control.{n}" for n in _public_classes(control)],
        "api/law": [f"clearance.controller.law.{n}" for n in _public_classes(law)],
        "api/engine": [f"clearance.server.engine.distance_engine.{n}" for n in _public_classes(distance_engine)],
    }
    for page, names in expect.items():
        assert names, page
        missing = sorted(set(names) - page_ids(site, page))
        assert not missing, f"{page} does not document {missing}"
    # and their members, e.g. the client's requests
    ids = page_ids(site, "api/client")
    for method in ("distance", "distance_batch", "motion_check", "put_cloud", "objects"):
        assert f"clearance.client.client.Client.{method}" in ids


def cli_sections(site: Path) -> dict[str, str]:
    """The CLI page's text by section: the id of each <h2> -> the text up to the next one."""
    raw = (site / "cli" / "index.html").read_text()
    parts = re.split(r'<h2 id="([^"]+)"', raw)
    return {parts[i]: " ".join(html.unescape(re.sub(r"<[^>]+>", " ", parts[i + 1])).split())
            for i in range(1, len(parts), 2)}


def test_the_cli_reference_holds_every_command_and_flag(site):
    from clearance.client.cli import SUBCOMMANDS, build_parser

    sections = cli_sections(site)
    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name in SUBCOMMANDS:
        section = sections.get(f"clearance-{name}")
        assert section is not None, f"no section for clearance {name}"
        shared = " ".join(v for k, v in sections.items() if k.startswith("shared-") and k[7:] in section.lower()
                          .replace(" ", "-"))
        for action in sub.choices[name]._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            for flag in action.option_strings:
                assert flag in section or flag in shared, f"clearance {name}: {flag} is not in the CLI reference"
            if action.help and action.help.strip() and action.option_strings:
                words = " ".join(action.help.replace("`", "").split())[:30]
                assert words in section or words in shared, \
                    f"clearance {name} {action.option_strings[0]}: its help {words!r} is not in the reference"

