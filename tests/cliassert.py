"""The one check of a command-line user error, shared by the CLI tests.

``tests/conftest.py`` appends this directory to ``sys.path``, so test modules import it as
``from cliassert import user_error`` (the project runs pytest with ``--import-mode=importlib``).
"""


def user_error(main, capsys, args, *words):
    """Run ``main(args)`` (a console script's body); assert a non-zero exit (argparse's
    ``SystemExit`` included), no traceback, and exactly one ``error:`` line on stderr holding
    every one of ``words``. Returns that line."""
    try:
        code = main(args)
    except SystemExit as exc:  # argparse errors
        code = exc.code
    out = capsys.readouterr()
    assert code != 0, out
    assert "Traceback" not in out.err
    lines = [line for line in out.err.splitlines() if "error:" in line]
    assert len(lines) == 1, out.err
    for w in words:
        assert w in lines[0], lines[0]
    return lines[0]
