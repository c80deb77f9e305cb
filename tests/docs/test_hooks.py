"""The site's griffe extension: the docstrings' ``name : what it is`` lines as list items."""
from __future__ import annotations

import importlib.util

import pytest
from docs.readme_blocks import ROOT

pytest.importorskip("griffe", reason="the site's tools are in the [docs] extra: pip install -e '.[docs]'")


def test_docstring_field_lines_become_list_items():
    spec = importlib.util.spec_from_file_location("griffe_fields", ROOT / "docs" / "_hooks" / "griffe_fields.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    doc = ("A client of one scene's server.\n\nsession : an open session, or None\n    to open one.\n"
           "lambda_max_m, eps_m : damping.\nAfter the list.\n\n```python\nx : not a field\n```")
    assert mod.fields_as_list(doc) == (
        "A client of one scene's server.\n\n- `session` : an open session, or None\n    to open one.\n"
        "- `lambda_max_m`, `eps_m` : damping.\n\nAfter the list.\n\n```python\nx : not a field\n```")
