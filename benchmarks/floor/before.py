"""The older tree of ``--before TREE``: its ``edge`` package imported under another name.

Owns everything the floor benchmark knows about an older checkout: :func:`check_tree` (what
makes a directory one: ``edge/features.py``, or the feature code as a package,
``edge/features/__init__.py``), :func:`load_before` (its ``edge`` package beside the current
one in the same process, every ``edge`` import of its code rewritten to the alias),
:func:`old_module` (one of its modules) and :func:`before_features` (its streaming feature
step set up as the daemon sets ours up).  The daemon of the older tree runs from TREE itself
(:func:`benchmarks.floor.daemon.run_daemon`), not through the alias.
"""

import importlib
import importlib.abc
import importlib.util
import re
import sys
from pathlib import Path

from edge.errors import UserError

ALIAS = "edge_before"


class _AliasFinder(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports ``ALIAS.x.y`` from ``ROOT/edge/x/y.py``, its own ``edge`` imports rewritten to
    ``ALIAS``: an older ``edge`` package beside the current one in the same process."""

    def __init__(self, alias, package_dir):
        self.alias, self.root = alias, Path(package_dir)

    def find_spec(self, name, path=None, target=None):
        if name != self.alias and not name.startswith(self.alias + "."):
            return None
        base = self.root.joinpath(*name.split(".")[1:])
        if (base / "__init__.py").is_file():
            return importlib.util.spec_from_file_location(
                name, base / "__init__.py", loader=self, submodule_search_locations=[str(base)])
        if base.with_suffix(".py").is_file():
            return importlib.util.spec_from_file_location(name, base.with_suffix(".py"),
                                                          loader=self)
        return None

    def create_module(self, spec):
        return None

    def exec_module(self, module):
        src = Path(module.__spec__.origin).read_text()
        src = re.sub(r"\b(from|import)\s+edge\b", lambda m: f"{m.group(1)} {self.alias}", src)
        exec(compile(src, module.__spec__.origin, "exec"), module.__dict__)  # noqa: S102


def check_tree(tree):
    """The ``--before`` directory as a Path, or a UserError naming what is missing.

    A tree holds its feature code as one module (``edge/features.py``) or as a package
    (``edge/features/__init__.py``); both are accepted.
    """
    tree = Path(tree)
    features = tree / "edge" / "features"
    if not (features.with_suffix(".py").is_file() or (features / "__init__.py").is_file()):
        raise UserError(f"--before {tree} holds no edge/features.py (nor edge/features/"
                        "__init__.py): give a directory with an older edge/ package, e.g. "
                        "'git archive COMMIT edge | tar -x -C DIR'")
    return tree


def load_before(tree, alias=ALIAS):
    """The older tree's ``edge`` package as ``alias`` (its modules importable under it)."""
    if alias not in sys.modules:
        sys.meta_path.insert(0, _AliasFinder(alias, Path(tree) / "edge"))
    return importlib.import_module(alias)


def old_module(tree, name, alias=ALIAS):
    """The older tree's module ``edge.<name>`` (e.g. ``"sources.synthetic"``) as
    ``alias.<name>``."""
    return importlib.import_module(f"{load_before(tree, alias).__name__}.{name}")


def before_features(tree, bundle_path, hop, alias=ALIAS):
    """The older tree's streaming features on ``bundle_path``, loaded by its own code.

    Set up as the daemon of that tree sets its own up: one new window every ``hop`` samples,
    invalid windows skipped, its config's stream options (saturation, settle).

    Returns
    -------
    StreamingFeatures
        The older tree's class; ``push(chunk)`` is what the benchmark times.
    """
    old_bundle = old_module(tree, "bundle", alias).load_bundle(bundle_path)
    old_config = old_module(tree, "config", alias).Config()
    old_features = old_module(tree, "features", alias)
    return old_features.StreamingFeatures(
        old_bundle.spec, old_bundle.state, step=hop, invalid="skip",
        saturation=old_config.stream.saturation_uv, settle=old_config.stream.settle_samples)
