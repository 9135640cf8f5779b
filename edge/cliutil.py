"""Shared plumbing of the command-line front ends: parser, flag types, outputs, user errors.

The contract every command of ``trr-edge`` and ``trr-export`` keeps:

- a user error (bad file, bad flag, bad config value, a missing optional package) is printed
  as one line ``PROG: error: ...`` naming the problem and the fix, with a non-zero exit and
  no traceback; argparse errors exit 2, :class:`~edge.errors.UserError` its ``exit_code``;
- Ctrl-C exits 130 with one line (saying what was kept, when the command keeps something);
- every option has a help text and every default is written one way, ``(default: X)``,
  added by :class:`HelpFormatter` (help texts never spell a default themselves);
- ``--version`` on the tool, ``-v/--verbose`` before or after the subcommand;
- one dialect: what a command reads is an option named by what it is (``--input``,
  ``--bundle``, ``--run``), what it writes is ``--out``; an old spelling (a positional, or
  ``bundle --quantize int8``) works for one release with one deprecation line on stderr, and
  the old and the new spelling together are a usage error (exit 2); ``--help`` shows only the
  new one (:func:`add_operand`, :func:`add_old_flag`);
- outputs are checked before the work starts: an existing output is never replaced without
  ``--force``, an output file must not be an existing directory (nor a directory an existing
  file), and missing parent directories are created (for files and directories alike, as
  ``mkdir -p`` would), right before writing.
"""

import argparse
import contextlib
import logging
import math
import sys
import textwrap
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

import edge
from edge.errors import UserError

# optional imports -> the extra that installs them (pyproject.toml)
OPTIONAL_PACKAGES = {
    "dynamixel_sdk": "trr-edge[hand]",
    "mne": "trr-edge[export]",
    "torch": "trr-edge[export]",
    "onnx": "trr-edge[export]",
    "pyriemann": "trr-edge[export]",
    "matplotlib": "trr-edge[export]",
    "mediapipe": "trr-edge[record]",
    "cv2": "trr-edge[record]",
}


def package_version():
    """The installed package's version (importlib.metadata), else the source tree's."""
    try:
        return version("trr-edge")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return edge.__version__


class HelpFormatter(argparse.HelpFormatter):
    """Appends ``(default: X)`` to an option's help when it has a meaningful default.

    No suffix for defaults of None (the option is off or comes from elsewhere; the help says
    so in the same form), False (a flag), or a count (``-v``).
    """

    def _fill_text(self, text, width, indent):
        """Each line of a description or epilog filled on its own (a list stays a list)."""
        out = []
        for line in text.splitlines():
            depth = len(line) - len(line.lstrip())  # an indented line is a list item
            lead = indent + " " * depth
            out.append(textwrap.fill(" ".join(line.split()), width, initial_indent=lead,
                                     subsequent_indent=lead + "    " * bool(depth))
                       if line.strip() else "")
        return "\n".join(out)

    def _get_help_string(self, action):
        text = action.help or ""
        if has_shown_default(action) and "%(default)" not in text:
            text += " (default: %(default)s)"
        return text


def has_shown_default(action):
    """True when :class:`HelpFormatter` writes ``(default: X)`` for this action."""
    return (action.option_strings and action.default not in (None, False, argparse.SUPPRESS)
            and not isinstance(action, (argparse._CountAction, argparse._VersionAction,
                                        argparse._HelpAction)))


class ArgumentParser(argparse.ArgumentParser):
    """argparse that exits 2 with a one-line message and the usage, no traceback."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", HelpFormatter)
        self._old_forms = []  # OldForm of add_operand / add_old_flag, in argument order
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(2, f"{self.prog}: error: {message}\n")

    def parse_known_args(self, args=None, namespace=None):
        namespace, rest = super().parse_known_args(args, namespace)
        if self._old_forms:
            self._take_old_forms(namespace)
        return namespace, rest

    def _take_old_forms(self, ns):
        """Move each old spelling's value to its option; one deprecation line for them all."""
        cmd = self.prog.partition(" ")[2]
        old, new, missing = [], [], []
        for form in self._old_forms:
            value = getattr(ns, form.hidden)
            delattr(ns, form.hidden)
            given = getattr(ns, form.dest)
            if value is not None:
                if given not in (None, False):
                    write = form.new if form.flag_form else " ".join(
                        f.new for f in self._old_forms if not f.flag_form)
                    what = (repr(form.old_text(value)) if form.flag_form else
                            f"the positional {value!r}")
                    self.error(f"{form.flag} given twice (as {form.flag} and as {what}); "
                               f"write '{cmd} {write}'")
                setattr(ns, form.dest, form.value(value))
                old.append(form.old_text(value) if form.flag_form else form.metavar)
                new.append(form.new)
            elif form.required and given is None:
                missing.append(form.flag)
        if missing:
            self.error(f"the following arguments are required: {', '.join(missing)}")
        if old:
            print(f"{self.prog.partition(' ')[0]}: '{cmd} {' '.join(old)}' is deprecated; "
                  f"write '{cmd} {' '.join(new)}'", file=sys.stderr)

    def format_usage(self):
        with self._operands_required():
            return super().format_usage()

    def format_help(self):
        with self._operands_required():
            return super().format_help()

    @contextlib.contextmanager
    def _operands_required(self):
        # argparse must not require an operand's option itself (its old positional may stand
        # in for it), but the usage shows it as what it is: required
        dests = {f.dest for f in self._old_forms if f.required}
        shown = [a for a in self._actions if a.option_strings and a.dest in dests]
        for a in shown:
            a.required = True
        try:
            yield
        finally:
            for a in shown:
                a.required = False


class OldForm:
    """An old spelling of an option: its hidden argument and what it stands for."""

    def __init__(self, hidden, dest, flag, metavar, required, flag_form, value):
        self.hidden, self.dest, self.flag, self.metavar = hidden, dest, flag, metavar
        self.required, self.flag_form, self.value = required, flag_form, value
        self.new = f"{flag} {metavar}" if metavar else flag

    def old_text(self, value):
        return f"{self.flag_form} {value}" if self.flag_form else value


def add_operand(parser, flag, metavar, help, required=True):
    """``flag METAVAR``: what a command reads (or writes), once a positional ``METAVAR``.

    The positional keeps working for one release (one deprecation line on stderr naming the
    new form) and is not shown in ``--help``; both at once exit 2.  Operands are added in the
    order of the old positionals.
    """
    dest = flag.lstrip("-").replace("-", "_")
    parser.add_argument(flag, metavar=metavar, dest=dest, help=help)
    hidden = f"_old_{dest}"
    parser.add_argument(hidden, nargs="?", help=argparse.SUPPRESS)
    parser._old_forms.append(OldForm(hidden, dest, flag, metavar, required, None, str))


def add_old_flag(parser, old_flag, new_flag, choices):
    """``old_flag CHOICE``, hidden, standing for the store-true ``new_flag`` for one release.

    E.g. ``bundle --quantize int8`` for ``bundle --int8``: one deprecation line on stderr, both
    at once exit 2.
    """
    dest = new_flag.lstrip("-").replace("-", "_")
    hidden = f"_old_{old_flag.lstrip('-').replace('-', '_')}"
    parser.add_argument(old_flag, choices=choices, dest=hidden, help=argparse.SUPPRESS)
    parser._old_forms.append(OldForm(hidden, dest, new_flag, None, False, old_flag,
                                     lambda _value: True))


def add_tool_options(parser):
    """``--version`` and ``-v/--verbose`` on the tool's top-level parser."""
    parser.add_argument("--version", action="version",
                        version=f"%(prog)s {package_version()}",
                        help="print the version and exit")
    parser.add_argument("-v", "--verbose", action="count", default=0,
                        help="more logging (repeat for debug)")


def add_command(sub, name, **kwargs):
    """A subcommand parser that also takes ``-v/--verbose`` after the subcommand."""
    p = sub.add_parser(name, **kwargs)
    # a separate dest: the subcommand's namespace would otherwise replace the count given
    # before the subcommand; main_for adds the two
    p.add_argument("-v", "--verbose", action="count", default=0, dest="verbose_sub",
                   help="more logging (repeat for debug)")
    return p


def add_force(parser, what="existing outputs"):
    parser.add_argument("--force", action="store_true",
                        help=f"overwrite {what} (without it the command refuses to start)")


# --------------------------------------------------------------------------- flag types
# argparse turns ArgumentTypeError into "argument --x: message" (exit 2, no traceback)


def positive_int(text):
    return int_at_least(1)(text)


def int_at_least(low):
    def parse(text):
        try:
            v = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
        if v < low:
            raise argparse.ArgumentTypeError(f"must be at least {low}, got {v}")
        return v

    parse.__name__ = f"int>={low}"
    return parse


def _float(text):
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return v


def positive_float(text):
    v = _float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be greater than 0, got {text}")
    return v


def nonnegative_float(text):
    v = _float(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"must be 0 or more, got {text}")
    return v


def rate_hz(text):
    """A prediction rate: a finite positive number (the bundle decides which are possible)."""
    v = _float(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(
            f"the prediction rate must be a positive number of predictions per second, got "
            f"{text}; use 10, 20 or 50")
    return v


# --------------------------------------------------------------------------- inputs, outputs


def input_file(path, flag="--input"):
    """An existing regular file, else a UserError saying what it is instead."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{flag} {path} is a directory; a file is expected (e.g. "
                        f"{path / 'Subject_01.fif'})")
    if not path.exists():
        raise UserError(f"{flag} {path} does not exist; check the path")
    return path


def _check_parents(path, flag):
    """Refuse a path below an existing file (``mkdir -p`` would fail there)."""
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise UserError(f"{flag} {path}: {parent} is a file, not a directory; "
                                "choose another location")
            return


def output_file(path, force, flag="--out", suffix=None):
    """Check an output file before the work starts; returns it as a Path.

    Parameters
    ----------
    suffix : str, optional
        Required file name ending (e.g. ``.npz``: numpy would otherwise append it and the
        command would report a name it did not write).
    """
    path = Path(path)
    if str(path).endswith(("/", "\\")) or path.is_dir():
        raise UserError(f"{flag} {path} is a directory; name a file"
                        f"{f' ending in {suffix}' if suffix else ''}, e.g. "
                        f"{path / ('pred' + (suffix or ''))}")
    if suffix and path.suffix.lower() != suffix:
        raise UserError(f"{flag} {path}: the output is a {suffix} file; name it "
                        f"{path}{suffix}")
    if path.exists() and not force:
        raise UserError(f"{flag} {path} exists; pass --force to overwrite it or choose "
                        "another name")
    _check_parents(path, flag)
    return path


def output_dir(path, force, names=(), flag="--out", any_content=False):
    """Check an output directory before the work starts; returns it as a Path.

    Parameters
    ----------
    names : iterable of str
        Files (relative to the directory) the command writes; any that exists needs --force.
    any_content : bool
        Treat any existing content as in the way (the command replaces the directory).
    """
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise UserError(f"{flag} {path} is a file; a directory is expected, choose another "
                        f"{flag}")
    _check_parents(path, flag)
    if not path.is_dir() or force:
        return path
    clash = [n for n in names if (path / n).exists()]
    if any_content and not clash and any(path.iterdir()):
        clash = sorted(p.name for p in path.iterdir())
    if clash:
        shown = ", ".join(clash[:4]) + (" ..." if len(clash) > 4 else "")
        raise UserError(f"{flag} {path} already holds {shown}; pass --force to overwrite or "
                        f"choose another {flag}")
    return path


def save_npz(path, **arrays):
    """``np.savez`` to a path checked by :func:`output_file`, creating missing parents."""
    import numpy as np

    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez(path, **arrays)
    except OSError as exc:
        raise UserError(f"cannot write {path}: {exc.strerror or exc}; choose another --out"
                        ) from exc
    return path


# --------------------------------------------------------------------------- running


def setup_logging(verbose=0):
    level = logging.DEBUG if verbose > 1 else logging.INFO
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s",
                        datefmt="%H:%M:%S", stream=sys.stderr)


def _missing_optional(exc):
    """The optional package whose ImportError caused ``exc`` (walking the chain), or None."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, ImportError) and exc.name:
            top = exc.name.split(".")[0]
            if top in OPTIONAL_PACKAGES:
                return top
        exc = exc.__cause__ or exc.__context__
    return None


def run(func, args, prog):
    """Call ``func(args)``; print a :class:`UserError` as one line and return its exit code.

    A missing optional package (an ImportError anywhere in the exception's chain) is a user
    error too: the line names the package and the extra that installs it.  A
    KeyboardInterrupt's message (what was kept, and where) is printed with it; exit 130.
    """
    try:
        return func(args) or 0
    except UserError as exc:
        print(f"{prog}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        print(f"{prog}: interrupted{f': {exc}' if str(exc) else ''}", file=sys.stderr)
        return 130
    except Exception as exc:
        package = _missing_optional(exc)
        if package is None:
            raise
        text = str(exc) or f"the Python package {package} is not installed"
        if "pip install" not in text:
            text += f"; install it: pip install '{OPTIONAL_PACKAGES[package]}'"
        print(f"{prog}: error: {text}", file=sys.stderr)
        return 1


def main_for(build_parser, prog, argv=None):
    """The body of a console script: parse, set up logging, run the chosen command."""
    args = build_parser().parse_args(argv)
    args.verbose = getattr(args, "verbose", 0) + getattr(args, "verbose_sub", 0)
    setup_logging(args.verbose)
    return run(args.func, args, prog)
