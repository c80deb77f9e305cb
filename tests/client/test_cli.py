"""The `clearance` command: every subcommand builds, and every flag of every command says its default."""
from __future__ import annotations

import argparse

import pytest

from clearance.client import cli
from clearance.proto.config import HelpFormatter


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


@pytest.mark.parametrize("name", sorted(cli.SUBCOMMANDS))
def test_every_flag_shows_its_default_in_help(name):
    sub = _subparsers(cli.build_parser(only=name))[name]
    fmt = HelpFormatter(prog=sub.prog)
    flags = [a for a in sub._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]
    assert flags, name
    for a in flags:
        text = fmt._get_help_string(a) % {"default": a.default}
        assert "default" in text, f"clearance {name} {a.option_strings[0]}: {text!r}"
    assert "default" in sub.format_help()  # the formatter is the subparser's own


def test_the_range_flag_of_serve_shows_its_value():
    sub = _subparsers(cli.build_parser(only="serve"))["serve"]
    assert "(default: 1.0)" in " ".join(sub.format_help().split())


def test_query_takes_q_in_joint_order_or_by_name():
    from clearance.client.query import _parse_q

    assert _parse_q("0.1, -2,3e-1") == [0.1, -2.0, 0.3]
    assert _parse_q("lbr_iiwa_joint_2=0.5,lbr_iiwa_joint_1=-1") == {"lbr_iiwa_joint_2": 0.5, "lbr_iiwa_joint_1": -1.0}
    with pytest.raises(SystemExit, match="--q: expected numbers or NAME=VALUE pairs"):
        _parse_q("j1=x")
