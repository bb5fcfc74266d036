"""Shared fixtures: a throwaway PostgreSQL server for the trace tests on both engines; and, in CI, no quiet
skips of the tests that need the real images, the wire-level cell or GigE.

The server (cell/trace/pgserver.py) starts once per test session, on first use; each test gets its own database.
``CELL_TEST_PG_SERVER`` (``<root>:<port>``) names a running one to use instead, left running at the end.
Where PostgreSQL is not installed the PostgreSQL variants are skipped with the reason, except in CI
(``CI=true``), where a missing server fails them.

A developer's machine may lack ``../shared/data/real``, a network namespace or Aravis, and such tests skip
there with the reason. In CI (``CI=true``) the same skip fails the test: a test is one of those when it
carries a marker of :data:`CI_REQUIRED_MARKERS` or its skip reason starts with one of
:data:`CI_REQUIRED_REASONS`. One exception: the real images are not part of the repository, so where the
folder itself is absent (``tests/real_data.py`` says where it is looked for) their tests skip in CI too, and
the run ends with a warning that counts them. Where the folder is there, a skipped real-data test fails.
"""

from __future__ import annotations

import itertools
import os
import secrets
import sys

import pytest
from real_data import REAL

# pytest keeps its assertion-rewritten test modules as .pyc files only where bytecode may be written: with
# PYTHONDONTWRITEBYTECODE (set on these machines) every collection rewrote the ~190 test modules again, 10
# of its 15 s CPU. Cached, a second collection takes 5. Nothing else changes (git ignores __pycache__).
sys.dont_write_bytecode = False

_counter = itertools.count(1)

#: Markers of tests that CI must run, never skip.
CI_REQUIRED_MARKERS: tuple[str, ...] = ("real_data", "gige")
#: Skip reasons (prefixes) of tests that CI must run: the real images, the wire-level cell, Aravis.
CI_REQUIRED_REASONS: tuple[str, ...] = (
    "real data not available",
    "real images not found",
    "wire-level cell cannot run here",
    "Aravis/GI not importable",
    "needs mosquitto",
    "needs node-opcua",
    "needs strace",
    "needs systemd-analyze",
)
#: The markers and reasons of the real-image tests (excused in CI only while the folder is absent).
REAL_DATA_MARKER = "real_data"
REAL_DATA_REASONS: tuple[str, ...] = CI_REQUIRED_REASONS[:2]
#: Real-image tests that skipped in CI because the folder is absent (for the warning at the end).
_excused: list[str] = []


def in_ci() -> bool:
    return os.environ.get("CI", "").strip().lower() in ("true", "1", "yes")


def _skip_reason(report: pytest.TestReport) -> str:
    longrepr = report.longrepr
    text = longrepr[2] if isinstance(longrepr, tuple) else str(longrepr)
    return text.removeprefix("Skipped: ")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    outcome = yield
    report = outcome.get_result()
    if not report.skipped or hasattr(report, "wasxfail") or not in_ci():
        return
    reason = _skip_reason(report)
    markers = [m for m in CI_REQUIRED_MARKERS if item.get_closest_marker(m) is not None]
    real_data = REAL_DATA_MARKER in markers or reason.startswith(REAL_DATA_REASONS)
    if real_data and not REAL.is_dir():
        _excused.append(item.nodeid)
        return
    if markers or reason.startswith(CI_REQUIRED_REASONS):
        why = f"marked {', '.join(markers)}" if markers else "needs what CI provides"
        report.outcome = "failed"
        report.longrepr = f"skipped in CI (CI=true), where this test must run ({why}): {reason}"


@pytest.fixture(scope="session")
def pg_server():
    from cell.trace.pgserver import PostgresUnavailable, ThrowawayPostgres

    shared = os.environ.get("CELL_TEST_PG_SERVER")  # one server for many test runs (scripts/mutation.py)
    if shared:
        yield ThrowawayPostgres.attach(shared)
        return
    try:
        server = ThrowawayPostgres().start()
    except PostgresUnavailable as exc:
        if in_ci():
            pytest.fail(f"PostgreSQL is required in CI: {exc}")
        pytest.skip(f"PostgreSQL not available: {exc}")
    yield server
    server.stop(remove=True)


@pytest.fixture
def pg_url(pg_server) -> str:
    """The URL of a new, empty database on the throwaway server."""
    # the pid and a count are unique within one server's life unless the server outlives this pytest run
    return pg_server.create_database(f"t{os.getpid()}_{next(_counter)}_{secrets.token_hex(4)}")


@pytest.fixture(params=["sqlite", "postgresql"])
def trace_db(request, tmp_path) -> str:
    """Where a trace test's DB lives: a SQLite file, then a PostgreSQL database (the same tests, both engines)."""
    if request.param == "sqlite":
        return str(tmp_path / "cell.db")
    return request.getfixturevalue("pg_url")


def pytest_sessionfinish(session):
    workeroutput = getattr(session.config, "workeroutput", None)
    if workeroutput is not None:  # a worker of pytest-xdist (-n): the controller prints the summary
        workeroutput["excused"] = list(_excused)


@pytest.hookimpl(optionalhook=True)
def pytest_testnodedown(node, error):
    """pytest-xdist's controller: the real-image tests a worker excused, for the summary below."""
    _excused.extend(getattr(node, "workeroutput", {}).get("excused", ()))


def pytest_terminal_summary(terminalreporter, exitstatus, config):
    if _excused:
        terminalreporter.write_line(
            f"WARNING: {len(_excused)} real-image tests did not run in CI: {REAL} is absent "
            "(set CELL_REAL_DATA_DIR or put the data beside the repository)",
            yellow=True,
            bold=True,
        )


# The tests' files (trace DBs, logs, images) live in RAM where the machine has a tmpfs: a durable commit
# there costs a system call, not a disk flush, so the many lots of the suite do not wait on the disk. What is
# tested is the order and number of the syncs (tests/test_trace_durable.py), not the disk's speed; the
# power-cut trials on a real disk are by hand (README, "Durable intents").
_RAM_TMP = "/dev/shm"
_ram_basetemp: list[str] = []


def pytest_configure(config):
    import tempfile

    if config.option.basetemp is None and os.path.isdir(_RAM_TMP) and os.access(_RAM_TMP, os.W_OK):
        path = tempfile.mkdtemp(prefix="washer-cell-tests-", dir=_RAM_TMP)
        config.option.basetemp = path
        _ram_basetemp.append(path)


def pytest_unconfigure(config):
    import shutil

    for path in _ram_basetemp:
        shutil.rmtree(path, ignore_errors=True)
