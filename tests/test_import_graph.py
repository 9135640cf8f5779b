"""The layout's import rules, read from the source (``tests/importgraph.py``):

- no import circle between the project's modules, counting imports inside functions;
- an import of the project's own modules inside a function says why, in a comment on its line
  or the line above (it keeps a start-up light, or ``--help`` fast);
- the device's runtime (``edge``) imports neither the workstation nor the hand bridge.
"""

import ast

from importgraph import ROOT, cycles, import_graph, one_cycle, project_modules


def test_no_module_imports_itself_round_a_circle():
    graph = import_graph()
    found = [" -> ".join(one_cycle(graph, c)) for c in cycles(graph)]
    assert not found, "import circles: " + "; ".join(found)


def test_the_circle_check_finds_a_circle_through_a_function_local_import(tmp_path):
    pkg = tmp_path / "edge"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "a.py").write_text("from edge.b import x\n")
    (pkg / "b.py").write_text("def f():\n    from edge import a\n    return a\n")
    (pkg / "c.py").write_text("import edge.a\n")
    graph = import_graph(tmp_path, ("edge",))
    assert graph["edge.b"] == {"edge.a": "local", "edge": "parent"}
    assert cycles(graph) == [["edge.a", "edge.b"]]


def test_the_circle_check_finds_a_package_that_reaches_back_into_itself(tmp_path):
    """A package ``__init__`` importing a registry that imports the package's own modules:
    the registry runs while the package is half-initialised."""
    edge = tmp_path / "edge"
    (edge / "kinds").mkdir(parents=True)
    (edge / "__init__.py").write_text("")
    (edge / "registry.py").write_text("from edge.kinds import one\n")
    (edge / "kinds" / "__init__.py").write_text("from edge import registry\n")
    (edge / "kinds" / "one.py").write_text("X = 1\n")
    graph = import_graph(tmp_path, ("edge",))
    assert cycles(graph) == [["edge.kinds", "edge.kinds.one", "edge.registry"]]
    # re-exports alone (a package importing its own parts) are no circle
    (edge / "kinds" / "__init__.py").write_text("from edge.kinds.one import X\n")
    assert cycles(import_graph(tmp_path, ("edge",))) == []


def _local_project_imports(path, modules):
    """``(line, statement)`` of each import of a project module inside a function of ``path``
    with no comment on its line, nor on the line above it or above its block of imports."""
    text = path.read_text(encoding="utf-8")
    lines = text.splitlines()
    tree = ast.parse(text)
    bare = []
    for fn in ast.walk(tree):
        if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        for node in ast.walk(fn):
            if isinstance(node, ast.ImportFrom) and (node.level or (node.module or "")
                                                     .split(".")[0] in ROOTS):
                pass
            elif isinstance(node, ast.Import) and any(a.name.split(".")[0] in ROOTS
                                                      for a in node.names):
                pass
            else:
                continue
            # the statement, the imports right above it (one block) and the line above those
            start = node.lineno - 1
            top = start
            while top and (lines[top - 1].strip().startswith(("from ", "import "))
                           or not lines[top - 1].strip()):
                top -= 1
            near = lines[max(top - 1, 0):node.end_lineno]
            if not any("#" in line for line in near):
                bare.append((node.lineno, lines[start].strip()))
    return bare


ROOTS = ("edge", "export", "firmware_bridge", "benchmarks")


def test_every_function_local_import_of_the_project_says_why():
    modules = project_modules()
    bare = []
    for path in sorted(modules.values()):
        for line, stmt in _local_project_imports(path, modules):
            bare.append(f"{path.relative_to(ROOT)}:{line}: {stmt}")
    assert not bare, ("imports inside functions with no reason given (move them to the top, "
                      "or say in a comment why they wait):\n" + "\n".join(bare))


def test_the_device_runtime_imports_neither_the_workstation_nor_the_hand_bridge():
    graph = import_graph()
    wrong = sorted(f"{v} -> {w}" for v, arrows in graph.items() if v.split(".")[0] == "edge"
                   for w in arrows if w.split(".")[0] in ("export", "firmware_bridge",
                                                          "benchmarks"))
    assert not wrong, wrong


def test_every_endpoint_module_imports_first():
    """The registry imports every kind's module and the kinds import the contract: whichever
    of them a program imports first, the import completes (a package's ``__init__`` that loads
    the registry must not meet a half-initialised kind)."""
    import subprocess
    import sys

    names = sorted(m for m in project_modules() if m.split(".")[:2] in (
        ["edge", "endpoints"], ["edge", "sources"], ["edge", "sinks"], ["edge", "view"],
        ["edge", "config"], ["edge", "validate"]) or m == "firmware_bridge.sink")
    assert "edge.endpoints.registry" in names and "edge.sources.lsl" in names
    code = ("import subprocess, sys\n"
            f"for m in {names!r}:\n"
            "    r = subprocess.run([sys.executable, '-c', 'import ' + m], capture_output=True,"
            " text=True)\n"
            "    if r.returncode:\n"
            "        print(m, r.stderr.strip().splitlines()[-1])\n")
    code += ("r = subprocess.run([sys.executable, '-c', 'from edge.endpoints import registry; "
             "print(sorted(registry.kinds(\\'hand\\')))'], capture_output=True, text=True)\n"
             "print('hands', r.stdout.strip(), r.stderr.strip())\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=ROOT, timeout=300)
    lines = out.stdout.strip().splitlines()
    assert out.returncode == 0 and len(lines) == 1, out.stdout + out.stderr
    # every hand is registered, and no plug-in was left out on the way
    assert lines[0] == "hands ['leap', 'lsl', 'none', 'serial', 'stdout']", lines[0]
