"""Bad input table: every case exits 2 with ONE line on stderr naming what is wrong, and writes nothing.

Each case runs ``cell`` in-process in an empty working folder holding only the case's input files; after it,
the folder must be byte-for-byte what it was (no ``out/``, no trace DB, no log file), and the one stderr
line must name the option, file or field at fault. The cases are the attacks of issue 8 ("Tracebacks or
hangs", "Accepted though wrong", the lot path) plus close relatives.
"""

from __future__ import annotations

import hashlib
import os
import struct
import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from cell.cli import main
from inputs.yaml_text import MAX_CONFIG_BYTES, MAX_RECIPE_BYTES, MAX_YAML_DEPTH
from vision.imageio import MAX_IMAGE_PIXELS

REPO = Path(__file__).resolve().parents[1]
EXISTING_LOT = "LOT-EXISTS"


def _png_header_only(width: int, height: int) -> bytes:
    """A PNG whose header says ``width`` x ``height`` with a single (short) compressed row: decoding it would
    need the full size, so a reader that does not check the header first fails differently (or hangs)."""

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * (width + 1))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b"")


def _small_png() -> bytes:
    import cv2
    import numpy as np

    ok, buf = cv2.imencode(".png", np.zeros((8, 8), np.uint8))
    assert ok
    return buf.tobytes()


def _sparse(path: Path, size: int, head: bytes = b"") -> None:
    """A file of ``size`` bytes without writing them (a hole): a 60 MB recipe costs nothing to make."""
    with open(path, "wb") as fh:
        fh.write(head)
        fh.truncate(size)


def _deep_flow(depth: int) -> str:
    return "schema_version: 1\nname: deep\ngeometry: " + "[" * depth + "]" * depth + "\n"


def _deep_block(depth: int, max_chars: int | None = None) -> str:
    """A mapping nested ``depth`` levels in block style, its first ``max_chars`` only (20000 levels would be
    400 MB: made only as far as it is written)."""
    lines, size = [], 0
    for i in range(depth):
        lines.append("  " * i + f"k{i}:\n")
        size += len(lines[-1])
        if max_chars is not None and size >= max_chars:
            return "".join(lines)[:max_chars]
    return "".join(lines) + "  " * depth + "v\n"


def _laughs(levels: int) -> str:
    """The "billion laughs": each level a list of nine aliases of the one before (9**levels values)."""
    lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
    lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Case:
    name: str
    argv: list[str]
    says: tuple[str, ...]  # words the one stderr line must contain (what and where)
    files: dict[str, Callable[[Path], None]] = field(default_factory=dict)


def _text(content: str) -> Callable[[Path], None]:
    return lambda p: p.write_text(content, encoding="utf-8")


def _bytes(content: bytes) -> Callable[[Path], None]:
    return lambda p: p.write_bytes(content)


def _shipped_recipe() -> str:
    text = (REPO / "recipes" / "ka-15.yaml").read_text(encoding="utf-8")
    assert "dispense: {reps: 3, speed: 5}" in text
    return text


def _symlinked_log(lot: str) -> Callable[[Path], None]:
    """``out/logs/NAME.jsonl`` a symlink to a file outside: the run must not append to the link's target."""

    def make(out: Path) -> None:
        (out / "logs").mkdir(parents=True)
        target = out / "victim.txt"
        target.write_text("precious\n")
        (out / "logs" / f"{lot}.jsonl").symlink_to(target)

    return make


BINARY = bytes(range(256)) * 8
RUN = ["run", "--sim", "--parts", "2", "--quiet", "--db", "trace.db"]
QUALIFY = ["recipe", "qualify", "ka-real", "--feeder", "feeder"]


def _feeder_folder(folder: Path) -> None:
    folder.mkdir()
    (folder / "a.png").write_bytes(_small_png())


FEEDER = {"feeder": _feeder_folder}

CASES = [
    Case(
        "recipe nested 20000 deep",
        [*RUN, "--recipe", "deep.yaml"],
        ("deep.yaml:", f"nested deeper than {MAX_YAML_DEPTH} levels"),
        {"deep.yaml": _text(_deep_flow(20_000))},
    ),
    Case(
        "recipe nested 20000 deep, block style",
        ["recipe", "validate", "deep.yaml"],
        ("deep.yaml", "larger than"),  # 20000 indented levels are 400 MB: the size limit comes first
        {"deep.yaml": _text(_deep_block(20_000, MAX_RECIPE_BYTES + 10))},
    ),
    Case(
        "recipe nested 40 deep, block style",
        ["recipe", "validate", "deep.yaml"],
        ("deep.yaml:", "nested deeper than"),
        {"deep.yaml": _text(_deep_block(40))},
    ),
    Case(
        "binary cell config",
        ["run", "--config", "cell.yaml", "--parts", "2", "--db", "trace.db"],
        ("cell.yaml", "not UTF-8"),
        {"cell.yaml": _bytes(BINARY)},
    ),
    Case(
        "cell config with a NUL byte",
        ["run", "--config", "cell.yaml", "--parts", "2", "--db", "trace.db"],
        ("cell.yaml", "not a text file", "#x0000"),
        {"cell.yaml": _bytes(b"name: lab\x00\n")},
    ),
    Case(
        "cell config over the size limit",
        ["run", "--config", "cell.yaml", "--parts", "2", "--db", "trace.db"],
        ("cell.yaml", "larger than"),
        {"cell.yaml": lambda p: _sparse(p, MAX_CONFIG_BYTES + 1, b"name: lab\n#")},
    ),
    Case(
        "cell config whose aliases expand to a billion values",
        ["run", "--config", "cell.yaml", "--parts", "2", "--db", "trace.db"],
        ("cell.yaml:", "aliases expand it to more than"),
        {"cell.yaml": _text(_laughs(10))},
    ),
    Case(
        "recipe with an alias to itself",
        ["recipe", "validate", "cyc.yaml"],
        ("cyc.yaml:1:", "alias refers to"),
        {"cyc.yaml": _text("a: &a [1, *a]\n")},
    ),
    Case(
        "--overlay x.txt",
        ["vision", "identify", "feeder.png", "--overlay", "x.txt"],
        ("--overlay", "x.txt", ".png"),
        {"feeder.png": _bytes(_small_png())},
    ),
    Case(
        "--polar-overlay x.txt",
        ["vision", "inspect", "closeup.png", "--polar-overlay", "x.txt"],
        ("--polar-overlay", "x.txt"),
        {"closeup.png": _bytes(_small_png())},
    ),
    Case(
        "--log /dev/full",
        [*RUN, "--log", "/dev/full"],
        ("--log", "/dev/full", "not a regular file"),
    ),
    Case(
        "--log in a folder that is a file",
        [*RUN, "--log", "afile/run.jsonl"],
        ("--log", "afile/run.jsonl", "cannot create"),
        {"afile": _text("")},
    ),
    Case(
        "binary io --map",
        ["device", "io", "--host", "127.0.0.1", "--map", "map.yaml", "read"],
        ("map.yaml", "not UTF-8"),
        {"map.yaml": _bytes(BINARY)},
    ),
    Case(
        "io --map that is a list",
        ["device", "io", "--host", "127.0.0.1", "--map", "map.yaml", "read"],
        ("map.yaml", "mapping"),
        {"map.yaml": _text("- 1\n- 2\n")},
    ),
    Case("--hopper 0", [*RUN, "--hopper", "0"], ("--hopper", "0", ">= 1")),
    Case("--hopper -5", [*RUN, "--hopper", "-5"], ("--hopper", "-5", ">= 1")),
    Case("--time-scale -1", [*RUN, "--time-scale", "-1"], ("--time-scale", "-1", "0..10")),
    Case("--time-scale nan", [*RUN, "--time-scale", "nan"], ("--time-scale", "nan", "finite")),
    Case("--time-scale inf", [*RUN, "--time-scale", "inf"], ("--time-scale", "inf", "finite")),
    Case(
        "sim serve --time-scale -1",
        ["sim", "serve", "--config", "cells/sim-wire.yaml", "--time-scale", "-1"],
        ("--time-scale", "-1"),
    ),
    Case("--parts 0", [*RUN[:2], "--parts", "0", "--db", "trace.db"], ("--parts", ">= 1")),
    Case("--parts 1e3", [*RUN[:2], "--parts", "1e3", "--db", "trace.db"], ("--parts", "integer")),
    Case("--stop-timeout-s nan", [*RUN, "--stop-timeout-s", "nan"], ("--stop-timeout-s", "finite")),
    Case(
        "device robot --port 70000",
        ["device", "robot", "--host", "127.0.0.1", "--port", "70000", "state"],
        ("--port", "1..65535"),
    ),
    Case(
        "60 MB recipe",
        [*RUN, "--recipe", "big.yaml"],
        ("big.yaml", "larger than"),
        {"big.yaml": lambda p: _sparse(p, 60 * 1024 * 1024, b"schema_version: 1\n#")},
    ),
    Case(
        "binary recipe",
        [*RUN, "--recipe", "bin.yaml"],
        ("bin.yaml", "not UTF-8"),
        {"bin.yaml": _bytes(BINARY)},
    ),
    Case(
        "20000x20000 PNG",
        ["vision", "identify", "huge.png"],
        ("huge.png", "20000 x 20000", str(MAX_IMAGE_PIXELS)),
        {"huge.png": _bytes(_png_header_only(20_000, 20_000))},
    ),
    Case(
        "image that is not an image",
        ["vision", "identify", "fake.png"],
        ("fake.png", "not a readable image"),
        {"fake.png": _bytes(BINARY)},
    ),
    Case(
        "fault plan with a duplicate key",
        [*RUN, "--faults", "plan.yaml"],
        ("plan.yaml:2:", "duplicate key 'device'"),
        {
            "plan.yaml": _text(
                "faults:\n  - {device: feeder, device: robot, kind: jam, trigger: {after_s: 1}}\n"
            )
        },
    ),
    Case(
        "labels CSV with a byte order mark (read as the header it is)",
        [*QUALIFY, "--labels", "labels.csv"],
        ("labels.csv:2", "washers 'x'", "whole number"),
        {**FEEDER, "labels.csv": _bytes(b"\xef\xbb\xbfimage,washers\r\na.png,x\r\n")},
    ),
    Case(
        "labels row with extra cells",
        [*QUALIFY, "--labels", "labels.csv"],
        ("labels.csv:2", "3 cells, the header has 2"),
        {**FEEDER, "labels.csv": _text("image,washers\na.png,3,7\n")},
    ),
    Case(
        "labels washers = 1e23",
        [*QUALIFY, "--labels", "labels.csv"],
        ("labels.csv:2", "washers", "whole number"),
        {**FEEDER, "labels.csv": _text("image,washers\na.png,1e23\n")},
    ),
    Case(
        "labels washers = 10**23 in digits",
        [*QUALIFY, "--labels", "labels.csv"],
        ("labels.csv:2", "washers", "<= 10000"),
        {**FEEDER, "labels.csv": _text("image,washers\na.png," + "1" + "0" * 23 + "\n")},
    ),
    Case(
        "labels pickable > washers",
        [*QUALIFY, "--labels", "labels.csv"],
        ("labels.csv:2", "pickable 5 is more than washers 3"),
        {**FEEDER, "labels.csv": _text("image,washers,pickable\na.png,3,5\n")},
    ),
    Case(
        'recipe with a quoted number (speed: "5")',
        ["recipe", "validate", "r.yaml"],
        ("r.yaml", "speed", "quoted string"),
        {
            "r.yaml": _text(
                _shipped_recipe().replace("dispense: {reps: 3, speed: 5}", 'dispense: {reps: 3, speed: "5"}')
            )
        },
    ),
    Case(
        "recipe that is a FIFO",
        ["recipe", "validate", "r.yaml"],
        ("r.yaml", "is a FIFO, not a recipe file"),
        {"r.yaml": lambda p: os.mkfifo(p)},
    ),
    Case(
        "log path that is a symlink",
        [*RUN, "--lot", "SYM1"],
        ("out/logs/sim-SYM1.jsonl", "symlink"),
        {"out": _symlinked_log("sim-SYM1")},  # the default log of lot SYM1 of cell sim
    ),
    Case("--lot ../../x", [*RUN, "--lot", "../../x"], ("--lot", "../../x", "lot id")),
    Case("--lot /tmp/x", [*RUN, "--lot", "/tmp/x"], ("--lot", "lot id")),
    Case("--resume ../x", [*RUN, "--resume", "../x"], ("--resume", "lot id")),
    Case("lot close ../x", ["lot", "close", "../x", "--reason", "r"], ("LOT", "lot id")),
    Case(
        "sim lot --lot ../x",
        ["sim", "lot", "--config", "cells/sim-wire.yaml", "--lot", "../x"],
        ("--lot", "lot id"),
    ),
]


def _snapshot(folder: Path) -> dict[str, str]:
    return {
        str(p.relative_to(folder)): (hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir")
        for p in sorted(folder.rglob("*"))
    }


def _run_case(argv: list[str], capsys) -> tuple[int, list[str]]:
    capsys.readouterr()
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse refuses an argument by exiting
        code = exc.code
    err = capsys.readouterr().err
    return code, [line for line in err.splitlines() if line.strip()]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input_exits_2_with_one_line_and_writes_nothing(case: Case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "cells").symlink_to(REPO / "cells")  # shipped configs by path, as a user would
    for name, make in case.files.items():
        make(tmp_path / name)
    before = _snapshot(tmp_path)
    code, lines = _run_case(case.argv, capsys)
    assert code == 2, lines
    assert len(lines) == 1, lines
    for word in case.says:
        assert word in lines[0], f"{word!r} not in {lines[0]!r}"
    assert "Traceback" not in lines[0]
    assert _snapshot(tmp_path) == before  # no out/, no DB, no log, no overlay


@pytest.fixture(scope="module")
def existing_lot(tmp_path_factory) -> Path:
    """A trace DB holding one finished lot, made by a real 1-part run."""
    folder = tmp_path_factory.mktemp("lot-exists")
    db = folder / "trace.db"
    argv = ["run", "--sim", "--parts", "1", "--quiet", "--lot", EXISTING_LOT]
    argv += ["--db", str(db), "--log", str(folder / "first.jsonl")]
    assert main(argv) == 0
    return db


def test_lot_of_an_existing_lot_is_refused_before_reset_and_writes_nothing(
    existing_lot: Path, tmp_path, monkeypatch, capsys
):
    monkeypatch.chdir(tmp_path)
    folder = existing_lot.parent
    before = _snapshot(folder)
    argv = ["run", "--sim", "--parts", "1", "--quiet", "--lot", EXISTING_LOT, "--reset"]
    argv += ["--db", str(existing_lot), "--log", str(folder / "second.jsonl")]
    code, lines = _run_case(argv, capsys)
    assert code == 2 and len(lines) == 1, lines
    assert "--lot" in lines[0] and EXISTING_LOT in lines[0] and "already exists" in lines[0]
    after = _snapshot(folder)
    # Reading the DB may leave SQLite's shared-memory index and an EMPTY write-ahead log beside it; the
    # DB file itself must be byte-identical and no row may wait in the WAL.
    wal = folder / "trace.db-wal"
    assert not wal.exists() or wal.stat().st_size == 0
    # the cell's lock file beside the DB (cell.cell_lock) is where the run was held, not a write of the trace
    after = {k: v for k, v in after.items() if k not in ("trace.db-wal", "trace.db-shm", "trace.db.sim.lock")}
    before = {
        k: v for k, v in before.items() if k not in ("trace.db-wal", "trace.db-shm", "trace.db.sim.lock")
    }
    assert after == before  # the DB untouched, no second log
    assert list(tmp_path.iterdir()) == []  # no out/ either
