"""CSV export of a report's selection: ``parts.csv``, ``steps.csv`` and ``alarms.csv`` (one row per record, the
trace's own column names, times in epoch seconds, JSON columns as JSON text)."""

from __future__ import annotations

import csv
from pathlib import Path

from cell.report.production import Detail
from cell.trace import schema as ts

EXPORTS = (("parts", ts.parts), ("steps", ts.part_steps), ("alarms", ts.alarms))


def export_csv(detail: Detail, out_dir: Path) -> list[tuple[Path, int]]:
    """Write the three files into ``out_dir`` (created); returns (path, rows) of each."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for name, table in EXPORTS:
        rows = getattr(detail, name)
        columns = [c.name for c in table.columns]
        path = out_dir / f"{name}.csv"
        with path.open("w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(columns)
            w.writerows([r[c] for c in columns] for r in rows)
        written.append((path, len(rows)))
    return written
