"""One dialect for both tools: inputs are named options, outputs ``--out``, int8 is ``--int8``.

Every old spelling (a positional, ``bundle --quantize int8``) still works for a release: the
same namespace (so the same command, result and exit), one deprecation line on stderr naming
the new form; the old and the new spelling together exit 2 with one line; ``--help`` shows
only the new form.  Real runs where they are cheap: record-playback, deploy, sync, recover.
"""

import argparse
import json

import numpy as np
import pytest
from testkit import user_error

from edge.cli import build_parser as edge_parser
from edge.cli import main as edge_main
from edge.recordings import read_recording
from export.cli import build_parser as export_parser
from export.cli import main as export_main
from export.labels.labelling import PacedAngles
from export.labels.record import record
from export.labels.stream import SessionStream
from export.recordings import write_recording
from export.synth import make_recording

TOOLS = {"trr-edge": edge_parser, "trr-export": export_parser}

# tool, the new form, the old form, the deprecation line the old form prints
FORMS = [
    ("trr-edge", ["record-playback", "--input", "r.fif", "--out", "o.csv"],
     ["record-playback", "r.fif", "o.csv"],
     "trr-edge: 'record-playback INPUT OUT' is deprecated; write 'record-playback --input "
     "INPUT --out OUT'"),
    ("trr-edge", ["deploy", "--bundle", "b", "--to", "dev"], ["deploy", "b", "--to", "dev"],
     "trr-edge: 'deploy BUNDLE' is deprecated; write 'deploy --bundle BUNDLE'"),
    ("trr-export", ["bundle", "--run", "r", "--out", "b"], ["bundle", "r", "--out", "b"],
     "trr-export: 'bundle RUN' is deprecated; write 'bundle --run RUN'"),
    ("trr-export", ["bundle", "--run", "r", "--out", "b", "--int8"],
     ["bundle", "--run", "r", "--out", "b", "--quantize", "int8"],
     "trr-export: 'bundle --quantize int8' is deprecated; write 'bundle --int8'"),
    ("trr-export", ["bundle", "--run", "r", "--out", "b", "--int8"],
     ["bundle", "r", "--out", "b", "--quantize", "int8"],
     "trr-export: 'bundle RUN --quantize int8' is deprecated; write 'bundle --run RUN "
     "--int8'"),
    ("trr-export", ["label-video", "--input", "v.mp4", "--out", "a.npz"],
     ["label-video", "v.mp4", "--out", "a.npz"],
     "trr-export: 'label-video VIDEO' is deprecated; write 'label-video --input VIDEO'"),
    ("trr-export", ["sync", "--input", "a.fif", "--out", "b.fif"],
     ["sync", "a.fif", "--out", "b.fif"],
     "trr-export: 'sync IN' is deprecated; write 'sync --input IN'"),
    ("trr-export", ["recover", "--input", "s/partial", "--out", "s"],
     ["recover", "s/partial", "--out", "s"],
     "trr-export: 'recover PARTIAL_DIR' is deprecated; write 'recover --input PARTIAL_DIR'"),
]
IDS = [" ".join(old) for _, _, old, _ in FORMS]

# tool, a form that gives one thing twice (old and new spelling), the flag the error names
BOTH = [
    ("trr-edge", ["record-playback", "r.fif", "o.csv", "--input", "r.fif"], "--input"),
    ("trr-edge", ["record-playback", "--input", "r.fif", "o.csv"], "--input"),
    ("trr-edge", ["record-playback", "--input", "r.fif", "--out", "o.csv", "x", "y"],
     "--input"),
    ("trr-edge", ["deploy", "b", "--bundle", "b", "--to", "dev"], "--bundle"),
    ("trr-export", ["bundle", "r", "--run", "r", "--out", "b"], "--run"),
    ("trr-export", ["bundle", "--run", "r", "--out", "b", "--int8", "--quantize", "int8"],
     "--int8"),
    ("trr-export", ["label-video", "v.mp4", "--input", "v.mp4", "--out", "a.npz"], "--input"),
    ("trr-export", ["sync", "a.fif", "--input", "a.fif", "--out", "b.fif"], "--input"),
    ("trr-export", ["recover", "p", "--input", "p", "--out", "s"], "--input"),
]


def subcommands(tool):
    for action in TOOLS[tool]()._actions:
        if isinstance(action, argparse._SubParsersAction):
            yield from action.choices.items()


def parse(tool, argv):
    return vars(TOOLS[tool]().parse_args(argv))


@pytest.mark.parametrize("tool,new,old,line", FORMS, ids=IDS)
def test_the_new_form_is_quiet_and_the_old_one_the_same_with_one_line(tool, new, old, line,
                                                                       capsys):
    args = parse(tool, new)
    assert capsys.readouterr().err == ""
    assert not [k for k in args if k.startswith("_")]  # the old spellings' slots are gone
    assert parse(tool, old) == args
    assert capsys.readouterr().err.splitlines() == [line]


@pytest.mark.parametrize("tool,argv,flag", BOTH, ids=[" ".join(a) for _, a, _ in BOTH])
def test_the_old_and_the_new_spelling_together_exit_2(tool, argv, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        TOOLS[tool]().parse_args(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    lines = [x for x in err.splitlines() if "error:" in x]
    assert len(lines) == 1 and f"{flag} given twice" in lines[0] and "write '" in lines[0]
    assert "deprecated" not in err


@pytest.mark.parametrize("tool,argv,missing", [
    ("trr-edge", ["record-playback"], "--input, --out"),
    ("trr-edge", ["record-playback", "r.fif"], "--out"),
    ("trr-edge", ["deploy", "--to", "dev"], "--bundle"),
    ("trr-export", ["bundle", "--out", "b"], "--run"),
    ("trr-export", ["recover", "--out", "s"], "--input"),
])
def test_an_operand_given_neither_way_is_required(tool, argv, missing, capsys):
    with pytest.raises(SystemExit) as exc:
        TOOLS[tool]().parse_args(argv)
    assert exc.value.code == 2
    assert f"the following arguments are required: {missing}" in capsys.readouterr().err


@pytest.mark.parametrize("tool,name", [(t, n) for t in TOOLS for n, _ in subcommands(t)])
def test_help_shows_options_only_and_no_old_spelling(tool, name):
    sub = dict(subcommands(tool))[name]
    text = sub.format_help()
    assert "positional arguments" not in text and "--quantize" not in text
    assert not [a for a in sub._actions if not a.option_strings and a.help != argparse.SUPPRESS]
    usage = sub.format_usage()
    # an operand's option is required, and its usage says so (no brackets)
    for form in sub._old_forms:
        if form.required:
            assert f" {form.flag} {form.metavar}" in usage and f"[{form.flag}" not in usage


@pytest.mark.parametrize("command,flag", [("run", "--int8"), ("replay", "--int8"),
                                          ("bundle", "--int8"), ("predict", "--int8")])
def test_one_spelling_of_int8(command, flag):
    tool = "trr-export" if command in ("bundle", "predict") else "trr-edge"
    sub = dict(subcommands(tool))[command]
    shown = {s for a in sub._actions if a.help != argparse.SUPPRESS for s in a.option_strings}
    assert flag in shown and "--quantize" not in shown and "--quantized" not in shown


def test_run_int8_reaches_the_config_and_its_validation(tiny_bundle, capsys):
    # the tiny bundle has no int8 model: --int8 (the config's quantized) is refused by the
    # validation run and check share, before any model is loaded
    user_error(edge_main, capsys, ["run", "--bundle", str(tiny_bundle / "bundle"), "--int8",
                                   "--duration", "0.1"], "int8")


# --------------------------------------------------------------------------- real runs


def run_both(main, new, old, capsys):
    """Run the new form, then the old one; their (exit, stdout, stderr)."""
    got = []
    for argv in (new, old):
        code = main(argv)
        out = capsys.readouterr()
        got.append((code, out.out, out.err))
    return got


def test_record_playback_both_forms_write_the_same_file(tiny_bundle, tmp_path, monkeypatch,
                                                        capsys):
    monkeypatch.setattr("time.time", lambda: 1.7e9)  # the file's time stamps start now
    fif = str(tiny_bundle / "data" / "Subject_01.fif")
    a, b = tmp_path / "a.csv", tmp_path / "b.csv"
    (ca, oa, ea), (cb, ob, eb) = run_both(
        edge_main, ["record-playback", "--input", fif, "--out", str(a)],
        ["record-playback", fif, str(b)], capsys)
    assert ca == cb == 0 and ea == ""
    assert oa.replace(str(a), "OUT") == ob.replace(str(b), "OUT")
    assert a.read_bytes() == b.read_bytes()
    assert len(eb.splitlines()) == 1 and "'record-playback --input INPUT --out OUT'" in eb


def test_deploy_both_forms(tiny_bundle, tmp_path, capsys):
    bundle, da, db = str(tiny_bundle / "bundle"), tmp_path / "a", tmp_path / "b"
    (ca, oa, ea), (cb, ob, eb) = run_both(
        edge_main, ["deploy", "--bundle", bundle, "--to", str(da), "--name", "v1"],
        ["deploy", bundle, "--to", str(db), "--name", "v1"], capsys)
    assert ca == cb == 0 and ea == ""
    assert oa.replace(str(da), "DEV") == ob.replace(str(db), "DEV")
    for dev in (da, db):
        assert (dev / "current").resolve() == (dev / "bundles" / "v1").resolve()
    assert eb.splitlines() == ["trr-edge: 'deploy BUNDLE' is deprecated; write 'deploy "
                               "--bundle BUNDLE'"]


def test_sync_both_forms(tmp_path, capsys):
    src = write_recording(make_recording(seed=0, subject=1, minutes=2.0, offset_ms=250),
                          tmp_path / "in.fif")
    a, b = tmp_path / "a.fif", tmp_path / "b.fif"
    (ca, oa, ea), (cb, ob, eb) = run_both(
        export_main, ["sync", "--input", str(src), "--out", str(a)],
        ["sync", str(src), "--out", str(b)], capsys)
    assert ca == cb == 0 and ea == "" and "labels lag the EMG by" in oa
    assert oa.replace(str(a), "OUT") == ob.replace(str(b), "OUT")
    np.testing.assert_array_equal(read_recording(a).angles, read_recording(b).angles)
    assert eb.splitlines() == ["trr-export: 'sync IN' is deprecated; write 'sync --input IN'"]


def test_recover_both_forms(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(SessionStream, "remove", lambda self: None)  # keep partial/
    s = tmp_path / "s"
    t = np.arange(0, 60, 1 / 30)
    record(s, minutes=1 / 60, source="synthetic", labels=PacedAngles(t, np.full((len(t), 15),
           150.0)), progress=lambda _line: None, install_signals=False)
    a, b = tmp_path / "a", tmp_path / "b"
    (ca, oa, ea), (cb, ob, eb) = run_both(
        export_main, ["recover", "--input", str(s / "partial"), "--out", str(a)],
        ["recover", str(s / "partial"), "--out", str(b)], capsys)
    assert ca == cb == 0 and ea == "" and "recovered" in oa
    assert oa.replace(str(a), "OUT") == ob.replace(str(b), "OUT")
    da, db = (json.loads((d / "session.json").read_text()) for d in (a, b))
    assert da["status"] == db["status"] == "interrupted"
    np.testing.assert_array_equal(read_recording(a / "recording.fif").emg,
                                  read_recording(b / "recording.fif").emg)
    assert eb.splitlines() == ["trr-export: 'recover PARTIAL_DIR' is deprecated; write "
                               "'recover --input PARTIAL_DIR'"]
