"""The `clearance` command: every subcommand builds; every flag of every command has help text that says its
default (or that it is required); a wrong flag gets the command's own usage and the close flags."""
from __future__ import annotations

import argparse
import subprocess
import sys

import pytest

from clearance.client import cli
from clearance.proto.config import HelpFormatter

#: Flags of files this branch may not edit, without help text yet: (command, flag) -> the line that fixes it.
PENDING_HELP: dict = {}  # (command, flag) -> why its help text is still missing (none now)
#: The real-time processes: each has --realtime (proto.lifecycle.REALTIME_PRIORITY).
REALTIME_COMMANDS = ("serve", "serve-live", "sim", "control")


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def _pending(name: str, *flags: str):
    """The parameter of command ``name``, strictly expected to fail while one of ``flags`` is PENDING_HELP."""
    why = [PENDING_HELP[(name, f)] for f in flags if (name, f) in PENDING_HELP]
    return pytest.param(name, marks=pytest.mark.xfail(strict=True, reason="; ".join(why))) if why else name


@pytest.mark.parametrize("name", sorted(cli.SUBCOMMANDS))
def test_every_flag_shows_its_default_or_that_it_is_required(name):
    sub = _subparsers(cli.build_parser(only=name))[name]
    fmt = HelpFormatter(prog=sub.prog)
    flags = [a for a in sub._actions if a.option_strings and not isinstance(a, argparse._HelpAction)]
    assert flags, name
    for a in flags:
        text = fmt._get_help_string(a) % {"default": a.default}
        if a.required:
            assert "(required)" in text and "default: none" not in text, \
                f"clearance {name} {a.option_strings[0]}: {text!r}"
        else:
            assert "default" in text, f"clearance {name} {a.option_strings[0]}: {text!r}"
    assert "default" in sub.format_help()  # the formatter is the subparser's own


@pytest.mark.parametrize("name", [_pending(n, "--log-level") for n in sorted(cli.SUBCOMMANDS)])
def test_every_flag_and_argument_of_every_command_has_help_text(name):
    sub = _subparsers(cli.build_parser(only=name))[name]
    bare = [a.option_strings[0] if a.option_strings else a.dest for a in sub._actions
            if not isinstance(a, argparse._HelpAction) and len((a.help or "").strip()) < 8]
    assert bare == [], f"clearance {name}: no help text for {bare}"


def test_required_flags_say_required_in_the_usage_text():
    upload = " ".join(_subparsers(cli.build_parser(only="upload"))["upload"].format_help().split())
    assert "--as NAME cloud name on the server (required)" in upload
    init = " ".join(_subparsers(cli.build_parser(only="secure-init"))["secure-init"].format_help().split())
    assert "(required)" in init and "(default: none)" not in init.split("--out", 1)[1].split("--", 1)[0]


@pytest.mark.parametrize("name", REALTIME_COMMANDS)
def test_every_real_time_process_has_the_realtime_flag_default_auto(name):
    sub = _subparsers(cli.build_parser(only=name))[name]
    flag = next((a for a in sub._actions if "--realtime" in a.option_strings), None)
    assert flag is not None, f"clearance {name}: no --realtime"
    assert tuple(flag.choices) == ("auto", "on", "off") and flag.default == "auto"


@pytest.mark.parametrize("argv, usage, hint", [
    (["serve", "--port", "7447"], "usage: clearance serve", "(--port: did you mean --listen?)"),
    (["serve-live", "--host=0.0.0.0"], "usage: clearance serve-live", "(--host: did you mean --listen?)"),
    (["query", "--port", "7447"], "usage: clearance query", "(--port: did you mean --connect?)"),
    (["sim", "--port", "7447"], "usage: clearance sim", "(--port: did you mean --connect?)"),
    (["info", "--scene-nme", "paper"], "usage: clearance info", "(--scene-nme: did you mean --scene-name?)"),
    (["upload", "f.ply", "--as", "env", "--spaceing-m", "0.03"], "usage: clearance upload",
     "(--spaceing-m: did you mean --spacing-m?)"),
])
def test_a_wrong_flag_prints_the_commands_own_usage_with_the_close_flag(argv, usage, hint, capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(argv)
    err = capsys.readouterr().err
    assert exit_.value.code == 2
    assert err.startswith(usage), err
    last = err.strip().splitlines()[-1]
    assert last.startswith(f"clearance {argv[0]}: error: unrecognized arguments: ") and last.endswith(hint), last


def test_a_wrong_flag_of_a_command_module_run_on_its_own_gets_the_hint_too():
    r = subprocess.run([sys.executable, "-m", "clearance.server.service.daemon", "--port", "7447"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and r.stderr.startswith("usage: clearance serve"), r.stderr
    assert r.stderr.strip().endswith("(--port: did you mean --listen?)"), r.stderr
    assert "Traceback" not in r.stderr


def test_an_unknown_command_names_the_close_one(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["serv", "--empty"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().endswith("unknown command 'serv': did you mean serve?")


def test_the_range_flag_of_serve_shows_its_value():
    sub = _subparsers(cli.build_parser(only="serve"))["serve"]
    assert "(default: 1.0)" in " ".join(sub.format_help().split())


def test_query_takes_q_in_joint_order_or_by_name():
    from clearance.client.query import _parse_q

    assert _parse_q("0.1, -2,3e-1") == [0.1, -2.0, 0.3]
    assert _parse_q("lbr_iiwa_joint_2=0.5,lbr_iiwa_joint_1=-1") == {"lbr_iiwa_joint_2": 0.5, "lbr_iiwa_joint_1": -1.0}
    with pytest.raises(SystemExit, match="--q: expected numbers or NAME=VALUE pairs"):
        _parse_q("j1=x")


def test_a_flag_before_any_command_is_refused_not_ignored(capsys):
    with pytest.raises(SystemExit) as exit_:
        cli.main(["--port=7447"])
    assert exit_.value.code == 2
    assert capsys.readouterr().err.strip().endswith("unrecognized arguments: --port=7447 (a COMMAND comes first: "
                                                    "clearance COMMAND --help)")
