"""docs/performance.md quotes one committed ``make bench`` run: every table row the scale model
prints from ``bench/results_last.json`` is in the doc, word for word."""

from __future__ import annotations

import json
from pathlib import Path

from bench import scale_model

ROOT = Path(__file__).resolve().parents[1]


def test_the_doc_holds_every_row_the_committed_run_prints():
    results = json.loads((ROOT / "bench" / "results_last.json").read_text())
    printed = scale_model.sections(results) + "\n" + scale_model.tables(results)
    rows = [line for line in printed.splitlines() if line.startswith("| ") and "---" not in line]
    doc = (ROOT / "docs" / "performance.md").read_text()
    missing = [row for row in rows if row not in doc]
    assert len(rows) > 50 and not missing, missing[:5]
