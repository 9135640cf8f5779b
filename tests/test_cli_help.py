"""The help of both tools is complete: every option explained, every default written one way."""

import argparse
import re

import pytest

from edge.cli import build_parser as edge_parser
from edge.cliutil import has_shown_default, package_version
from export.cli import build_parser as export_parser


def subparsers(parser):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def all_actions():
    for tool, build in (("trr-edge", edge_parser), ("trr-export", export_parser)):
        parser = build()
        for action in parser._actions:
            if not isinstance(action, argparse._SubParsersAction):
                yield tool, "", parser, action
        for name, sub in subparsers(parser):
            for action in sub._actions:
                yield tool, name, sub, action


ACTIONS = list(all_actions())


@pytest.mark.parametrize("tool,command,parser,action", ACTIONS,
                         ids=[f"{t} {c} {a.dest}" for t, c, _, a in ACTIONS])
def test_every_option_has_help_and_one_default_style(tool, command, parser, action):
    assert action.help and action.help.strip(), f"{tool} {command} {action.dest}: no help"
    formatter = parser._get_formatter()
    text = formatter._expand_help(action) if action.help else ""
    # the one style: "(default: X)"; never "(default X)", "(25)", "(default)" or "default 0"
    for m in re.finditer(r"default", text):
        assert text[m.start() - 1 : m.end() + 1] == "(default:", (tool, command, text)
    assert text.count("(default:") <= 1, text
    if has_shown_default(action):
        assert f"(default: {action.default})" in text, text
    assert not re.search(r"\(\d+(\.\d+)?\)", text), text


def test_both_tools_have_version(capsys):
    for build, prog in ((edge_parser, "trr-edge"), (export_parser, "trr-export")):
        with pytest.raises(SystemExit) as exc:
            build().parse_args(["--version"])
        assert exc.value.code == 0
        assert capsys.readouterr().out.strip() == f"{prog} {package_version()}"


def test_every_subcommand_takes_verbose_and_writers_take_force():
    writers = {"replay", "record-playback", "synth", "train", "bundle", "predict", "evaluate",
               "demo", "label-video", "sync", "record", "session", "recover", "measure-int8"}
    for build in (edge_parser, export_parser):
        for name, sub in subparsers(build()):
            flags = {s for a in sub._actions for s in a.option_strings}
            assert {"-v", "--verbose"} <= flags, name
            assert ("--force" in flags) == (name in writers), name


def test_synth_counts_and_train_lists():
    p = export_parser()
    assert p.parse_args(["synth", "--out", "d", "--count", "3"]).count == 3
    assert p.parse_args(["train", "--data", "d", "--out", "r", "--subjects",
                         "Subject_01"]).subjects == "Subject_01"
