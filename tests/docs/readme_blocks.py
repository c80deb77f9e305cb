"""The README's parts the docs tests read: its sections and their fenced code blocks."""
from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
QUICK_START = "Five-minute quick start"
FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


@dataclass(frozen=True)
class Block:
    lang: str
    text: str


def section(markdown: str, title: str) -> str:
    """The text of the ``## title`` section (up to the next ``## ``); KeyError when there is none."""
    m = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", markdown, re.S | re.M)
    if m is None:
        raise KeyError(f"README.md has no section '## {title}'")
    return m.group(1)


def blocks(markdown: str) -> list[Block]:
    """The fenced code blocks, in order, with their language tags ('' when none)."""
    return [Block(m.group(1), m.group(2)) for m in FENCE.finditer(markdown)]


def commands(block: Block) -> list[str]:
    """The shell commands of an ``sh`` block: one a line (a trailing backslash continues it), comments dropped."""
    out, cur = [], ""
    for line in block.text.splitlines():
        cur += line.rstrip()
        if cur.endswith("\\"):
            cur = cur[:-1] + " "
            continue
        if cur.strip() and not cur.lstrip().startswith("#"):
            out.append(cur.strip())
        cur = ""
    return out


def quick_start_blocks() -> list[Block]:
    return blocks(section(README.read_text(), QUICK_START))
