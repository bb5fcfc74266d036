"""Shared fixtures: a throwaway PostgreSQL server for the trace tests on both engines.

The server (cell/pgserver.py) starts once per test session, on first use; each test gets its own database.
Where PostgreSQL is not installed the PostgreSQL variants are skipped with the reason, except in CI
(``CI=true``), where a missing server fails them.
"""

from __future__ import annotations

import itertools
import os

import pytest

_counter = itertools.count(1)


@pytest.fixture(scope="session")
def pg_server():
    from cell.pgserver import PostgresUnavailable, ThrowawayPostgres

    try:
        server = ThrowawayPostgres().start()
    except PostgresUnavailable as exc:
        if os.environ.get("CI") == "true":
            pytest.fail(f"PostgreSQL is required in CI: {exc}")
        pytest.skip(f"PostgreSQL not available: {exc}")
    yield server
    server.stop(remove=True)


@pytest.fixture
def pg_url(pg_server) -> str:
    """The URL of a new, empty database on the throwaway server."""
    return pg_server.create_database(f"t{os.getpid()}_{next(_counter)}")


@pytest.fixture(params=["sqlite", "postgresql"])
def trace_db(request, tmp_path) -> str:
    """Where a trace test's DB lives: a SQLite file, then a PostgreSQL database (the same tests, both engines)."""
    if request.param == "sqlite":
        return str(tmp_path / "cell.db")
    return request.getfixturevalue("pg_url")
