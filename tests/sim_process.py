"""Start a simulator process the way ``cell sim serve`` does and wait for its JSON ready line."""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import threading
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def start_simulator(
    module: str, *args: str, stdin: bool = False, timeout_s: float = 15.0
) -> tuple[subprocess.Popen, dict]:
    """``python -m sim_adapters.<module> ARGS`` and its ready line; the test fails naming the module and the
    end of its stderr when no ready line comes within ``timeout_s`` (stderr goes to a file, so a chatty
    simulator never blocks on a full pipe)."""
    err = tempfile.TemporaryFile(mode="w+")  # noqa: SIM115 (open for as long as the process runs)
    proc = subprocess.Popen(
        [sys.executable, "-m", f"sim_adapters.{module}", *args],
        cwd=REPO,
        stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
        stdout=subprocess.PIPE,
        stderr=err,
        text=True,
        bufsize=1,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.append(proc.stdout.readline()), daemon=True)
    reader.start()
    reader.join(timeout_s)
    if not lines or not lines[0]:
        proc.kill()
        proc.wait(10)
        err.seek(0)
        pytest.fail(f"{module} did not start: {err.read()[-500:]}")
    return proc, json.loads(lines[0])
