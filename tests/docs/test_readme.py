"""The README is a five-minute page: short, opening with the two commands (the second is what .ci/run runs), its
links resolving; and neither it nor the site reads like a lab notebook."""
from __future__ import annotations

import re
from pathlib import Path

import pytest
from docs.readme_blocks import README, ROOT, blocks, commands

MAX_LINES = 250
DOCS = ROOT / "docs"
#: prose that belongs in `git log` and CHANGELOG.md, not in a page a user reads: sessions, issue numbers as
#: explanations, "before this change", dates of runs (a figure carries its machine and command, not its day)
LAB_NOTEBOOK = [
    re.compile(r"\bthis session\b", re.I),
    re.compile(r"\bsession \d+\b", re.I),
    re.compile(r"\bissue #?\d+\b", re.I),
    re.compile(r"\bbefore this (change|branch|session)\b", re.I),
    re.compile(r"\b(19|20)\d\d-[01]\d-[0-3]\d\b"),
]
CODE = re.compile(r"^```.*?^```|`[^`]+`", re.S | re.M)


def prose(markdown: str) -> str:
    """The text with code blocks and code spans blanked out (quoted program output is what a program says), and
    HTML comments dropped; lines kept where they were, for the line numbers."""
    markdown = re.sub(r"<!--.*?-->", lambda m: "\n" * m.group(0).count("\n"), markdown, flags=re.S)
    return CODE.sub(lambda m: "\n" * m.group(0).count("\n"), markdown)


def lab_notebook_words(markdown: str) -> list[tuple[int, str]]:
    text = prose(markdown)
    return [(text.count("\n", 0, m.start()) + 1, m.group(0)) for p in LAB_NOTEBOOK for m in p.finditer(text)]


def user_pages() -> list[Path]:
    """README.md and the site's pages (docs/_pending is the other engineers' drafts, not a page yet)."""
    return [README, *sorted(p for p in DOCS.rglob("*.md") if "_pending" not in p.relative_to(DOCS).parts)]


def test_the_readme_is_at_most_250_lines():
    n = len(README.read_text().splitlines())
    assert n <= MAX_LINES, f"README.md: expected at most {MAX_LINES} lines, got {n}"


def test_the_readme_opens_with_the_two_commands_and_ci_runs_the_second():
    text = README.read_text()
    first = blocks(text)[0]
    before = text[: text.index("```")]
    assert "\n## " not in before, "the two commands come before the first section"
    cmds = commands(first)
    assert len(cmds) == 2, f"the first code block: expected the two commands, got {cmds}"
    setup_and_run, tests = cmds
    assert setup_and_run.startswith("python3 -m venv .venv && ") and setup_and_run.endswith("clearance demo")
    assert tests.startswith("python3 -m venv .venv && ") and tests.endswith("python -m pytest -q")
    # .ci/run runs the README's test command, its pip quiet
    ci = (ROOT / ".ci" / "run").read_text()
    assert tests.replace("pip install ", "pip install -q ") in ci, f".ci/run does not run {tests!r}"


def test_the_readme_says_how_to_install_the_browser_tests_chromium():
    head = README.read_text().split("\n## ")[0]
    assert "apt-get install -y chromium chromium-driver" in head


def test_the_readmes_links_resolve():
    text = prose(README.read_text())
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    assert links, "the README links into the site"
    for link in links:
        if re.match(r"[a-z]+://", link):
            continue
        target = (ROOT / link.split("#")[0]).resolve()
        assert target.exists(), f"README.md links to {link}, which does not exist"


@pytest.mark.parametrize("page", user_pages(), ids=lambda p: str(p.relative_to(ROOT)))
def test_no_lab_notebook_wording(page):
    found = lab_notebook_words(page.read_text())
    assert not found, f"{page.relative_to(ROOT)}: " + "; ".join(f"line {n}: {w!r}" for n, w in found)


def test_the_wording_check_finds_what_it_looks_for():
    text = ("In this session the p99 fell.\nsession 5's figures\n(issue 16; any order)\n"
            "before this change it was 2.\nmeasured 2026-12-15\n`2026-12-21 11:37:13 INFO` is a log line\n")
    assert [w for _, w in lab_notebook_words(text)] == [
        "this session", "session 5", "issue 16", "before this change", "2026-12-15"]
