"""The project's import graph, read from the source (nothing is imported).

Every ``import`` statement counts, at the top of a module or inside a function, except those
under ``if TYPE_CHECKING:``.  ``from a.b import c`` is an arrow to ``a.b.c`` when that is a
module of the project, else to ``a.b``; relative imports are resolved against the importing
module.  Imports of other distributions are left out.  Importing ``a.b.c`` runs ``a/b/__init__``
first, so every module also has an arrow to its package (``"parent"``); a package's arrows down
to its own modules (its re-exports) are not followed round a circle, so a circle is a package
whose ``__init__`` reaches, through another module, back into itself.
"""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("edge", "export", "firmware_bridge", "benchmarks")


def project_modules(root=ROOT, packages=PACKAGES):
    """``{dotted name: path}`` of every module of the project's packages."""
    found = {}
    for pkg in packages:
        for path in sorted((root / pkg).rglob("*.py")):
            rel = path.relative_to(root).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


def _type_checking(node):
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _walk(tree):
    """The import statements of a module with whether each is inside a function."""
    stack = [(tree, False)]
    while stack:
        node, local = stack.pop()
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.If) and _type_checking(child):
                continue
            inner = local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef,
                                                ast.Lambda))
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child, inner
            stack.append((child, inner))


def _resolve(name, node, modules, is_package):
    """The project modules an import statement in module ``name`` reaches."""
    if isinstance(node, ast.Import):
        targets = [a.name for a in node.names]
        return [t for t in (_known(t, modules) for t in targets) if t]
    base = node.module or ""
    if node.level:
        parts = name.split(".")
        if not is_package:
            parts = parts[:-1]
        parts = parts[:len(parts) - (node.level - 1)]
        base = ".".join(parts + ([base] if base else []))
    out = []
    for alias in node.names:
        full = f"{base}.{alias.name}" if base else alias.name
        hit = full if full in modules else _known(base, modules)
        if hit:
            out.append(hit)
    return out


def _known(dotted, modules):
    """``dotted`` or its nearest enclosing module of the project, or None."""
    while dotted:
        if dotted in modules:
            return dotted
        dotted = dotted.rpartition(".")[0]
    return None


def import_graph(root=ROOT, packages=PACKAGES):
    """``{module: {imported module: "top" | "local"}}`` over the project's modules."""
    modules = project_modules(root, packages)
    graph = {}
    for name, path in modules.items():
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        arrows = graph.setdefault(name, {})
        for node, local in _walk(tree):
            for target in _resolve(name, node, modules, path.name == "__init__.py"):
                if target != name:
                    if arrows.get(target) != "top":
                        arrows[target] = "local" if local else "top"
        parent = name.rpartition(".")[0]
        if parent in modules and parent not in arrows:
            arrows[parent] = "parent"
    return graph


def _followed(graph):
    """The arrows a circle may use: all but a package's arrows down into itself."""
    return {v: [w for w in arrows if not w.startswith(v + ".")] for v, arrows in graph.items()}


def cycles(graph):
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, on, stack, out = {}, {}, set(), [], []
    counter = [0]
    graph = _followed(graph)

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return sorted(out)


def one_cycle(graph, component):
    """A shortest closed path through the first module of ``component`` (for messages)."""
    graph = _followed(graph)
    start = component[0]
    members = set(component)
    paths = {start: [start]}
    queue = [start]
    while queue:
        v = queue.pop(0)
        for w in sorted(graph.get(v, ())):
            if w == start:
                return paths[v] + [start]
            if w in members and w not in paths:
                paths[w] = paths[v] + [w]
                queue.append(w)
    return component


def package_arrows(graph):
    """``{(from package, to package): count}`` between the top-level packages."""
    counts = {}
    for v, arrows in graph.items():
        for w, how in arrows.items():
            if how == "parent":
                continue
            a, b = v.split(".")[0], w.split(".")[0]
            if a != b:
                counts[(a, b)] = counts.get((a, b), 0) + 1
    return counts
