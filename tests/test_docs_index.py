"""The documentation index (docs/README.md) links every page of docs/ and only pages that
exist; docs/architecture.md names every module of the project and only modules that exist."""

import re
from pathlib import Path

from importgraph import project_modules

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"


def test_the_index_links_every_page_and_only_pages_that_exist():
    index = (DOCS / "README.md").read_text()
    linked = {(DOCS / m).resolve() for m in re.findall(r"\]\(([^)#]+\.md)\)", index)}
    pages = {p.resolve() for p in DOCS.rglob("*.md") if p.name != "README.md"}
    assert not {p for p in linked if not p.exists()}, "links to missing pages"
    assert pages <= linked, sorted(str(p.relative_to(DOCS)) for p in pages - linked)


def _named_modules(text):
    """Module paths written in backticks, e.g. `edge/endpoints/registry.py`."""
    return set(re.findall(r"`((?:edge|export|firmware_bridge|benchmarks)/[\w/]+\.py)`", text))


def test_the_architecture_page_names_every_module_and_only_modules_that_exist():
    text = (DOCS / "architecture.md").read_text()
    named = _named_modules(text)
    files = {str(p.relative_to(ROOT)) for p in project_modules().values()}
    files = {f for f in files if not f.endswith("__main__.py")}
    assert not named - files, f"named but missing: {sorted(named - files)}"
    assert not files - named, f"not named: {sorted(files - named)}"
