"""Capturing structured log entries in a test without leaking log configuration into the next one."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import structlog


@contextlib.contextmanager
def captured_logs() -> Iterator[list[dict]]:
    """The log entries made inside the block. Objects that bind their logger when they are made must be made
    inside it. The configuration a CLI test before may have left (a level filter) is set aside for the block
    and put back after it, so the next test sees what it would have seen."""
    saved = structlog.get_config() if structlog.is_configured() else None
    structlog.reset_defaults()
    try:
        with structlog.testing.capture_logs() as logs:
            yield logs
    finally:
        structlog.reset_defaults()  # not configured, as before, unless it was
        if saved is not None:
            structlog.configure(**saved)
