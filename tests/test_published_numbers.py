"""Published numbers: every results table in README.md and docs/ is a block that scripts/tables.py regenerates
from result files, and the published text equals what the files give."""

from __future__ import annotations

import gzip
import importlib.util
import json
import re
from pathlib import Path
from typing import Any

import pytest

from compact_agent.io import read_json

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]


@pytest.fixture(scope="module")
def tables() -> Any:
    spec = importlib.util.spec_from_file_location("tables", ROOT / "scripts" / "tables.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_published_tables_equal_their_result_files(tables: Any, page: Path) -> None:
    assert tables.stale_blocks(page) == [], f"{page}: run python scripts/tables.py"


def test_an_edited_cell_is_caught(tables: Any, tmp_path: Path) -> None:
    text = (ROOT / "README.md").read_text()
    m = tables.BLOCK.search(text)
    assert m is not None, "README.md has no generated table"
    body = m["body"]
    first = re.search(r"\d+\.\d", body)
    assert first is not None
    changed = body[:first.start()] + ("1" if body[first.start()] != "1" else "2") + body[first.start() + 1:]
    page = tmp_path / "page.md"
    page.write_text(text[:m.start("body")] + changed + text[m.end("body"):])
    assert tables.stale_blocks(page) == [m["name"]]
    assert tables.main(["--check", str(page)]) == 1
    tables.main([str(page)])  # regenerating restores the published text
    assert page.read_text() == text


def test_unknown_table_name_is_refused(tables: Any) -> None:
    with pytest.raises(ValueError, match=r"page.md: table 'nope' is not one of"):
        tables.regenerate("<!-- table:nope -->\n| x |\n<!-- /table -->\n", "page.md")


# Pages another branch owns (their tables are theirs to move into generated blocks).
OWNED_ELSEWHERE = {"docs/scenarios.md"}  # four reference tables there (reward, config ranges, memory gap) are not generated yet


def _results_tables_outside_blocks(text: str, blocks: re.Pattern[str]) -> list[str]:
    """Header rows of Markdown tables that report measured rates (success, Go SR, ...) outside generated blocks."""
    bare = re.sub(r"```.*?```", "", blocks.sub("", text), flags=re.S).splitlines()
    return [head for head, sep in zip(bare, bare[1:], strict=False)
            if head.startswith("|") and sep.startswith("|---") and re.search(r"success|Go SR|Stop SR|collision", head)]


@pytest.mark.parametrize("page", [p for p in PAGES if str(p.relative_to(ROOT)) not in OWNED_ELSEWHERE],
                         ids=lambda p: str(p.relative_to(ROOT)))
def test_results_tables_are_generated(tables: Any, page: Path) -> None:
    assert _results_tables_outside_blocks(page.read_text(), tables.BLOCK) == []


def test_readme_has_no_number_without_a_file() -> None:
    # Numbers an audit found in the README with no result file behind them, or stale.
    text = (ROOT / "README.md").read_text()
    for stale in ("92.6", "86.8", "70.4", "82-99", "50 policies"):
        assert stale not in text


def test_read_json_reads_plain_gzipped_and_the_gz_beside_a_plain_name(tmp_path: Path) -> None:
    data = {"metrics": {"success_rate": 0.5}, "records": [{"seed": 1}]}
    (tmp_path / "a.json").write_text(json.dumps(data))
    (tmp_path / "b.json.gz").write_bytes(gzip.compress(json.dumps(data).encode()))
    assert read_json(tmp_path / "a.json") == data
    assert read_json(tmp_path / "b.json.gz") == data
    assert read_json(tmp_path / "b.json") == data  # X.json absent: X.json.gz is read
    with pytest.raises(FileNotFoundError, match=r"c\.json: no such file \(nor c\.json\.gz beside it\)"):
        read_json(tmp_path / "c.json")
    (tmp_path / "d.json.gz").write_bytes(b"not gzip")
    with pytest.raises(ValueError, match=r"d\.json\.gz: expected a JSON file"):
        read_json(tmp_path / "d.json.gz")


def test_results_folders_are_small_and_say_what_they_back() -> None:
    results = ROOT / "docs" / "results"
    total = sum(p.stat().st_size for p in results.rglob("*") if p.is_file())
    assert total < 20e6, f"docs/results holds {total / 1e6:.1f} MB (limit 20 MB)"
    for folder in (p for p in results.iterdir() if p.is_dir()):
        assert (folder / "README.md").is_file(), f"{folder}: no README.md saying what it backs"
    big = [p for p in results.rglob("*.json") if "records" in read_json(p)]
    assert big == [], f"per-episode records kept uncompressed: {big[:3]}"
