"""The ``udwer`` command explains itself: every option of every subcommand has help, and ``--version``."""

from __future__ import annotations

import argparse
import importlib.metadata

import pytest

from deploy.cli import build_parser, main
from protocol.codec import PROTOCOL_VERSION


def subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    (sub,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


def test_every_option_of_every_subcommand_has_help():
    parser = build_parser()
    commands = subcommands(parser)
    assert {"run", "config", "study", "report", "bench", "router", "learner", "actor", "expert"} <= set(commands)
    options = [(name, a) for name, sub in [("udwer", parser), *commands.items()] for a in sub._actions
               if not isinstance(a, (argparse._HelpAction, argparse._SubParsersAction))]
    assert len(options) >= 71
    undocumented = [f"{name} {'/'.join(a.option_strings) or a.dest}" for name, a in options if not (a.help or "").strip()]
    assert undocumented == []


def test_log_level_is_one_of_the_named_levels_in_any_case():
    parser = build_parser()
    assert parser.parse_args(["report", "x", "--log-level", "debug"]).log_level == "DEBUG"
    assert parser.parse_args(["bench"]).log_level == "WARNING"
    with pytest.raises(SystemExit):
        parser.parse_args(["router", "--log-level", "LOUD"])


def test_version_names_the_package_and_its_wire_protocol(capsys):
    with pytest.raises(SystemExit) as exited:
        main(["--version"])
    assert exited.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"udwer {importlib.metadata.version('udwer')}, wire protocol {PROTOCOL_VERSION}, ")
