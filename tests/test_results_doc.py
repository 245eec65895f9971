"""docs/results.md: Table I renders as one markdown table (a paragraph inside it cuts the rows after it off)."""

from __future__ import annotations

from pathlib import Path

RESULTS = Path(__file__).resolve().parents[1] / "docs" / "results.md"


def test_table_i_is_one_table_with_every_model() -> None:
    lines = RESULTS.read_text(encoding="utf-8").splitlines()
    start = lines.index("## Table I")
    header = next(i for i in range(start, len(lines)) if lines[i].startswith("| model | method |"))
    end = next(i for i in range(header, len(lines)) if not lines[i].startswith("|"))
    models = [line.split("|")[1].strip() for line in lines[header + 2 : end]]
    assert set(models) == {"idealized", "realistic", "thermal"}, models
    after = [line for line in lines[end : lines.index("What agrees with the paper:")] if line.startswith("|")]
    assert after == [], "table rows after the table's end are not part of it"
