"""The documentation: `make docs` (mkdocs, strict) builds, and no file refers to documents outside the repository."""

from __future__ import annotations

import importlib.util
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.skipif(importlib.util.find_spec("mkdocs") is None,
                    reason="mkdocs is not installed (it is in the dev extra: pip install -e '.[dev]')")
def test_mkdocs_strict_build(tmp_path: Path) -> None:
    # Strict: a warning (a broken link or anchor, a docs/ page missing from the nav) fails the build.
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file",
                           str(ROOT / "mkdocs.yml"), "--site-dir", str(tmp_path / "site")],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "site" / "index.html").is_file()
    assert (tmp_path / "site" / "contracts" / "index.html").is_file()


def test_every_docs_page_is_in_the_nav() -> None:
    import yaml

    def pages(node: object) -> list[str]:
        if isinstance(node, str):
            return [node]
        if isinstance(node, list):
            return [p for item in node for p in pages(item)]
        if isinstance(node, dict):
            return [p for value in node.values() for p in pages(value)]
        return []

    nav = pages(yaml.safe_load((ROOT / "mkdocs.yml").read_text())["nav"])
    pages_on_disk = [p.relative_to(ROOT / "docs") for p in (ROOT / "docs").rglob("*.md")]
    # docs/results/ holds data (mkdocs.yml `exclude_docs`), not pages.
    assert sorted(nav) == sorted(str(p) for p in pages_on_disk if p.parts[0] != "results")


def test_no_reference_to_documents_outside_the_repository() -> None:
    # The design document the project started from is not in the repository: text points at docs/ instead.
    outside = re.compile(r"\b" + "DES" + r"IGN\b")  # split so that this file does not match itself
    files = [p for d in ("docs", "compact_agent", "envs", "tests", "scripts", "recipes")
             for p in sorted((ROOT / d).rglob("*")) if p.suffix in (".md", ".py", ".yaml", ".yml")]
    files += [ROOT / name for name in ("README.md", "mkdocs.yml", "Makefile", "pyproject.toml")]
    hits = [f"{p.relative_to(ROOT)}:{i}" for p in files
            for i, line in enumerate(p.read_text().splitlines(), 1) if outside.search(line)]
    assert not hits, f"references to the design document outside the repository: {hits}"


USER_PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").rglob("*.md"))]


def test_no_lab_notebook_in_the_user_docs() -> None:
    # The docs are for users; the chronological record is git history. No "session N", no dated or numbered log
    # headings ("## Run of 2026-12-14", "## Measured in ..."), nor references to them.
    session = re.compile(r"\bsessions? \d+|\bsession-\d+", re.IGNORECASE)
    dated = re.compile(r"^#+ .*(\b20\d\d-\d\d-\d\d\b|\bRun of\b|\bMeasured in\b)")
    hits = [f"{p.relative_to(ROOT)}:{i}: {line.strip()[:80]}" for p in USER_PAGES
            for i, line in enumerate(p.read_text().splitlines(), 1) if session.search(line) or dated.search(line)]
    assert not hits, "lab-notebook text in the user docs:\n" + "\n".join(hits)


def test_readme_is_short_and_has_the_two_commands() -> None:
    text = (ROOT / "README.md").read_text()
    assert len(text.splitlines()) <= 150
    assert "make quickstart" in text and "make test" in text
    # A glob inside quotes is not expanded by the shell: `pip install 'dist/*.whl[ray]'` fails as written.
    assert not re.search(r"""pip install ['"][^'"$]*\*""", text)
