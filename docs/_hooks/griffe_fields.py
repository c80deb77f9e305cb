"""A griffe extension for the API pages: the project's docstrings list names as ``name : what it is`` lines
(pytransform3d's style, with no section header), which Markdown would run together into one paragraph; each such
line becomes a list item, its name in code, its indented continuation lines part of the item."""
from __future__ import annotations

import re
from typing import Any

from griffe import Extension

FIELD = re.compile(r"^(?P<names>[A-Za-z_][\w.*]*(?:, ?[A-Za-z_][\w.*]*)*) : (?P<rest>\S.*)$")


def fields_as_list(text: str) -> str:
    """``name : text`` lines at the start of a line (not inside a fenced block) as Markdown list items."""
    out: list[str] = []
    fenced = in_item = False
    for line in text.splitlines():
        if line.lstrip().startswith("```"):
            fenced = not fenced
        m = None if fenced else FIELD.match(line)
        if m:
            if out and out[-1].strip() and not in_item:
                out.append("")  # a list needs a blank line after a paragraph
            names = ", ".join(f"`{n.strip()}`" for n in m.group("names").split(","))
            out.append(f"- {names} : {m.group('rest')}")
            in_item = True
            continue
        if in_item and line.strip() and not line.startswith((" ", "\t")):
            out.append("")  # an unindented line after the items ends the list
            in_item = False
        elif not line.strip():
            in_item = False
        out.append(line)
    return "\n".join(out)


class FieldLists(Extension):
    def on_instance(self, *, obj: Any, **kwargs: Any) -> None:
        if obj.docstring is not None:
            obj.docstring.value = fields_as_list(obj.docstring.value)
