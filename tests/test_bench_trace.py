"""`cell bench trace`'s command-against-its-query part on a small trace: the SQL the bare driver sends is the report's
own (recorded by its reader), and both sides are processes of their own."""

from __future__ import annotations

import os

from cell.bench.trace import _command_vs_query, _fill, _report_sql
from cell.logs import configure_logging
from cell.report.reader import VERSION_SQL
from cell.trace.engine import make_engine, parse_target, upgrade


def test_the_bare_query_is_the_reports_own_sql_in_a_process_of_its_own(pg_url):
    configure_logging(os.devnull, level="warning")
    engine = make_engine(parse_target(pg_url))
    with engine.connect() as conn, conn.begin():
        upgrade(conn, cell_id="bench")
    engine.dispose()
    _fill(pg_url, parts=40, cells=2)
    sent = _report_sql(pg_url)
    assert sent[0] == (VERSION_SQL, ())
    assert any(sql.startswith("SELECT cell_id, lot_id, count(*)") and "FROM parts" in sql for sql, _ in sent)
    assert all("%s" not in sql or params for sql, params in sent)  # every placeholder has its value
    versus = _command_vs_query(pg_url, runs=1)
    assert versus["statements"] == len(sent)
    assert versus["query_s"] > 0 and versus["command_s"] > 0
    assert versus["command_over_query"] > 0 and versus["target_ratio"] == 1.5
