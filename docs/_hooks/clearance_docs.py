"""MkDocs hooks of the documentation site: the CLI reference from the argparse parsers, the API's sources.

- ``cli.md`` holds the marker ``<!-- cli-reference -->``; at build time it is replaced by every
  subcommand of ``clearance.client.cli`` as its parser describes it (usage, each argument group,
  every flag with the help text ``--help`` prints), so a new flag never needs a hand edit.
- mkdocstrings reads the sources statically (griffe), by import name. The four folders install
  under one implicit namespace package, ``clearance`` (setuptools ``package-dir``), which no
  folder of the checkout is named; a temporary tree of links ``clearance/<pkg> -> <pkg>`` gives
  griffe the import names, and is removed after the build.
"""
from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from mkdocs.exceptions import PluginError
from mkdocs.plugins import event_priority

MARKER = "<!-- cli-reference -->"
ROOT = Path(__file__).resolve().parents[2]
PACKAGES = ("proto", "server", "client", "controller")
_api_src: str | None = None


@event_priority(100)  # before mkdocstrings makes its handlers
def on_config(config: Any) -> Any:
    global _api_src
    _api_src = tempfile.mkdtemp(prefix="clearance-api-src-")
    ns = Path(_api_src, "clearance")
    ns.mkdir()
    for pkg in PACKAGES:
        (ns / pkg).symlink_to(ROOT / pkg, target_is_directory=True)
    plugin = config["plugins"].get("mkdocstrings")
    if plugin is None:
        raise PluginError("clearance_docs: the mkdocstrings plugin is not configured")
    python = plugin.config["handlers"].setdefault("python", {})
    python["paths"] = [_api_src, *python.get("paths", [])]
    return config


def on_post_build(config: Any) -> None:
    if _api_src is not None:
        shutil.rmtree(_api_src, ignore_errors=True)


def on_build_error(error: Exception) -> None:
    if _api_src is not None:
        shutil.rmtree(_api_src, ignore_errors=True)


def on_page_markdown(markdown: str, page: Any, config: Any, files: Any) -> str:
    if page.file.src_uri != "cli.md":
        return markdown
    if MARKER not in markdown:
        raise PluginError(f"cli.md: the marker {MARKER} is missing: the reference would not be generated")
    return markdown.replace(MARKER, cli_reference())


# ---------------------------------------------------------------- the CLI reference
def cli_reference() -> str:
    """Markdown of every subcommand: a section each, the argument groups that several commands
    share (the Zenoh transport flags) written once, at the end, and linked from each command."""
    from clearance.client.cli import SUBCOMMANDS, build_parser

    saved = {k: os.environ.pop(k) for k in list(os.environ) if k.startswith("CLEARANCE_")}
    try:  # defaults read from CLEARANCE_* at parser build time: document the ones without them
        parser = build_parser()
    finally:
        os.environ.update(saved)
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    groups: dict[str, list[tuple[str, str]]] = {}  # group title -> [(command, markdown of its table)]
    for name in SUBCOMMANDS:
        for title, table in _groups(sub.choices[name]):
            groups.setdefault(title, []).append((name, table))
    shared = {t for t, v in groups.items() if len(v) > 1 and len({table for _, table in v}) == 1}
    out = [_summary(SUBCOMMANDS)]
    for name, (_, help_) in SUBCOMMANDS.items():
        out.append(_command(name, help_, sub.choices[name], shared))
    for title in sorted(shared):
        users = ", ".join(f"`{n}`" for n, _ in groups[title])
        out.append(f"## {title} (shared) {{#{_anchor(title)}}}\n\nThe same flags on {users}.\n\n"
                   f"{groups[title][0][1]}")
    return "\n\n".join(out) + "\n"


def _summary(subcommands: dict[str, tuple[str, str]]) -> str:
    rows = "\n".join(f"| [`clearance {n}`](#clearance-{n}) | {_cell(h)} |" for n, (_, h) in subcommands.items())
    return "| command | what it does |\n|---|---|\n" + rows


def _command(name: str, help_: str, p: argparse.ArgumentParser, shared: set[str]) -> str:
    usage = p.format_usage().strip().removeprefix("usage: ")
    parts = [f"## `clearance {name}` {{#clearance-{name}}}", _cell(help_), f"```text\n{usage}\n```"]
    for title, table in _groups(p):
        if title in shared:
            parts.append(f"**{title}**: the [shared flags](#{_anchor(title)}).")
        else:
            parts.append(f"**{title}**\n\n{table}")
    return "\n\n".join(parts)


def _groups(p: argparse.ArgumentParser) -> list[tuple[str, str]]:
    """(title, markdown table) of each argument group of ``p`` that has arguments other than --help."""
    fmt = p._get_formatter()
    out = []
    for g in p._action_groups:
        actions = [a for a in g._group_actions if not isinstance(a, argparse._HelpAction)]
        if not actions:
            continue
        rows = [f"| {_flags(fmt, a)} | {_cell(_help(fmt, a))} |" for a in actions]
        title = g.title[0].upper() + g.title[1:] if g.title else "Options"
        out.append((title, "| argument | meaning |\n|---|---|\n" + "\n".join(rows)))
    return out


def _flags(fmt: argparse.HelpFormatter, a: argparse.Action) -> str:
    if not a.option_strings:
        return f"`{fmt._metavar_formatter(a, a.dest)(1)[0]}` (positional)"
    return ", ".join(f"`{s}`" for s in fmt._format_action_invocation(a).split(", "))


def _help(fmt: argparse.HelpFormatter, a: argparse.Action) -> str:
    """The help text as ``--help`` prints it (defaults expanded by the project's HelpFormatter; none
    when the flag has no help text, as ``--help`` prints none)."""
    return fmt._expand_help(a) if a.help and a.help.strip() else ""


def _cell(text: str) -> str:
    return " ".join(text.split()).replace("|", "\\|").replace("<", "&lt;").replace("*", "\\*")


def _anchor(title: str) -> str:
    return "shared-" + "-".join(title.lower().split())
