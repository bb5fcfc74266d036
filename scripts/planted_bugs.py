"""Plants each known bug in a scratch copy of the repository and shows that the suite catches it.

Each row is a small wrong change that once survived the whole suite, with the tests that must now fail on
it. For every row the script copies the repository (without .venv, .git and outputs) to a temporary folder,
applies the change there, runs the named tests against the copy and expects them to fail; the working tree
is never touched. It also runs the same tests on the unchanged copy first, so a test that fails anyway
cannot pass for a catch.

Usage: .venv/bin/python scripts/planted_bugs.py [NAME ...]     (exit 0: every bug caught; 1: one survived)
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
SKIP_DIRS = {".venv", ".git", "out", "mutants", "__pycache__", ".pytest_cache", ".hypothesis", ".ruff_cache"}


@dataclass(frozen=True)
class Planted:
    name: str
    path: str  # file, relative to the repository
    old: str  # text replaced (every occurrence must exist; ``count`` of them are replaced)
    new: str
    tests: tuple[str, ...]  # pytest arguments: node ids or files plus -k
    count: int = 1


PLANTED: tuple[Planted, ...] = (
    Planted(
        "anyfeed-least-severe",
        "adapters/anyfeed.py",
        "ranked = sorted(failures, key=lambda f: -f[1])",
        "ranked = sorted(failures, key=lambda f: f[1])",
        ("tests/test_anyfeed.py", "-k", "test_readiness_after_each_error_code and m23"),
    ),
    Planted(
        "teeth-pitch-abs",
        "vision/teeth.py",
        "if abs(dev) > nominal.pitch_tol_deg:",
        "if dev > nominal.pitch_tol_deg:",
        ("tests/test_teeth_verdict.py", "-k", "tolerance_in_mm"),
    ),
    Planted(
        "teeth-long-as-short",
        "vision/teeth.py",
        '"short" if d < 0 else "long"',
        '"short"',
        ("tests/test_teeth_verdict.py", "-k", "tolerance"),
        count=2,
    ),
    Planted(
        "vplus-done-more-than-6",
        "adapters/vplus.py",
        "if len(texts) != 6:",
        "if len(texts) < 6:",
        ("tests/test_vplus.py", "-k", "six_values"),
    ),
    Planted(
        "vplus-empty-err-is-a-code",
        "adapters/vplus.py",
        'error_code=None if err in ("0", "") else err',
        'error_code=None if err in ("0",) else err',
        ("tests/test_vplus.py", "-k", "error_field"),
    ),
    Planted(
        "vplus-break-fault-keeps-state",
        "adapters/vplus.py",
        'if row.state_unknown and (skill in MOTION_SKILLS or skill == "break"):',
        "if row.state_unknown and skill in MOTION_SKILLS:",
        ("tests/test_vplus.py", "-k", "reply_to_break"),
    ),
    Planted(
        "trace-part-number-count",
        "cell/trace/store.py",
        "stmt = sa.select(sa.func.coalesce(sa.func.max(col), 0) + 1)",
        "stmt = sa.select(sa.func.count() + 1)",
        ("tests/test_trace_report.py", "-k", "never_given_out_twice and sqlite"),
    ),
)


def _copy(dst: Path) -> None:
    def ignore(_dir: str, names: list[str]) -> set[str]:
        return {n for n in names if n in SKIP_DIRS or n.endswith(".pyc")}

    shutil.copytree(REPO, dst, ignore=ignore)


def _pytest(root: Path, tests: tuple[str, ...]) -> tuple[int, float]:
    env = {**os.environ, "PYTHONPATH": str(root), "PYTHONDONTWRITEBYTECODE": "1"}
    env.pop("CI", None)  # the scratch copy has no ../shared beside it; nothing selected here needs it
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests],
        cwd=root,
        env=env,
        capture_output=True,
        text=True,
    )
    return proc.returncode, time.monotonic() - t0


def check(bug: Planted, scratch: Path) -> tuple[bool, str]:
    """``(caught, line)`` for one planted bug, in a fresh copy under ``scratch``."""
    root = scratch / bug.name
    _copy(root)
    target = root / bug.path
    text = target.read_text()
    found = text.count(bug.old)
    if found != bug.count:
        return (
            False,
            f"{bug.name}: {bug.path} has {found} of {bug.old!r}, expected {bug.count}: table is stale",
        )
    rc, _ = _pytest(root, bug.tests)
    if rc != 0:
        return False, f"{bug.name}: the tests fail without the bug (exit {rc}): fix them first"
    target.write_text(text.replace(bug.old, bug.new))
    rc, dt = _pytest(root, bug.tests)
    caught = rc == 1  # 1 = tests failed; anything else (usage, collection) is not a catch
    verdict = "caught" if caught else f"SURVIVED (exit {rc})"
    return caught, f"{bug.name:32s} {verdict:20s} {dt:5.1f} s  {' '.join(bug.tests)}"


def main(argv: list[str]) -> int:
    chosen = [b for b in PLANTED if not argv or b.name in argv]
    unknown = set(argv) - {b.name for b in PLANTED}
    if unknown:
        print(f"planted_bugs: unknown name(s) {', '.join(sorted(unknown))}", file=sys.stderr)
        return 2
    ok = True
    with tempfile.TemporaryDirectory(prefix="planted-") as tmp:
        for bug in chosen:
            caught, line = check(bug, Path(tmp))
            ok &= caught
            print(line, flush=True)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
