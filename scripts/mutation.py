"""Mutation testing of the modules whose wrong behaviour must not pass the suite, one module at a time.

For a module the script copies the repository (without .venv, .git and outputs) to ``out/mutation/<name>/``,
writes a ``[tool.mutmut]`` section there that mutates only that module's file and runs only the test files
that cover it, runs ``mutmut run`` with one worker, and prints the score over the functions named for it:
killed / (all - equivalent). Equivalent mutants (a change no behaviour can tell apart) are listed per module
in ``EQUIVALENT`` with the reason; they are left out of the score, every other survivor counts against it
(a mutant that no selected test runs counts as a survivor).

Usage (from the repository, with the test extra installed):
    .venv/bin/python scripts/mutation.py                 # every module, one after the other
    .venv/bin/python scripts/mutation.py strategy teeth  # chosen modules
    .venv/bin/python scripts/mutation.py --list          # the module -> tests mapping
Exit 0 when every chosen module reaches ``TARGET``, 1 otherwise. The survivors are printed by name; show one
with ``cd out/mutation/<name> && ../../../.venv/bin/mutmut show <mutant>``.
"""

from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
OUT = REPO / "out" / "mutation"
SKIP_DIRS = {".venv", ".git", "out", "mutants", "__pycache__", ".pytest_cache", ".hypothesis", ".ruff_cache"}
PACKAGES = ("adapters", "cell", "vision", "sim_adapters", "recipes", "cells")
TARGET = 0.90


@dataclass(frozen=True)
class Module:
    path: str  # the file mutated
    tests: tuple[str, ...]  # pytest arguments selecting the tests that cover it
    functions: tuple[str, ...] = ()  # scored functions (mutmut's "x_<name>" / "xǁClassǁmethod"); () = all


MODULES: dict[str, Module] = {
    "strategy": Module(
        "cell/core/strategy.py",
        (
            "tests/test_strategy.py",
            "tests/test_strategy_messages.py",
            "tests/test_recipe.py",
            "-m",
            "not slow",
        ),
    ),
    "teeth": Module(
        "vision/teeth.py",
        ("tests/test_teeth_verdict.py",),
        functions=("_verdict",),  # the verdict part; the measuring algorithms are the vision suite's
    ),
    "anyfeed": Module(
        "adapters/anyfeed.py",
        ("tests/test_anyfeed.py", "-m", "not slow"),
        # error ranking, the readiness state and the motion request check. The reply loop (_exchange_raw,
        # 195 mutants) and run() (89) take ~6 s a mutant with this file's simulator fixtures: too long for a
        # shared machine in one sitting; add them here for a longer run
        functions=("_failed", "_require_ready", "_forget", "validate_run"),
    ),
    "vplus": Module(
        "adapters/vplus.py",
        ("tests/test_vplus.py", "-m", "not slow"),
        # reply parsing, the state a reply reports, the workspace check, error replies and the unknown state
        functions=("parse_reply", "_number", "to_state", "violation", "_raise_error", "_mark_unknown"),
    ),
    "modbus_io": Module("adapters/modbus_io.py", ("tests/test_modbus_io.py", "-m", "not slow")),
    "workflow": Module("cell/core/workflow.py", ("tests/test_workflow_core.py",)),
    "trace": Module(
        "cell/trace/db.py",
        (
            "tests/test_trace_report.py",
            "tests/test_trace_plant.py",
            "tests/test_trace_physical.py",
            "-m",
            "not slow",
            "-k",
            "not postgresql",
        ),
        # what decides where a washer is and which number it gets; the engine, schema, spool and field
        # plumbing are exercised by every test of the file, their mutants mostly crash it
        functions=(
            "new_part",
            "reconcile",
            "physical_state",
            "load_pallet",
            "intend",
            "settle_intent",
            "answer_uncertain",
            "empty_reject_bin",
            "max_part_number",
            "reopen_lot",
            "_bin_add",
            "_occupy",
            "clear_alarm",
            "summarize_parts",
        ),
    ),
}

#: Mutants excluded from the score because no behaviour can tell them apart, with the reason.
EQUIVALENT: dict[str, dict[str, str]] = {
    "strategy": {
        "x_condition_holds__mutmut_4": "the raise is unreachable: conditions are canonical after validation",
        "x_condition_holds__mutmut_12": "canonical conditions always carry their operator: the '==' fallback is dead",
        "x__spaced__mutmut_7": "the same dead '==' fallback, in the table's text",
        "xǁFeederStrategyǁdecide__mutmut_29": "after the loop: the default row matches everything (unreachable)",
        "xǁFeederStrategyǁdecide__mutmut_30": "the same unreachable assertion's text",
        "xǁFeederStrategyǁdecide__mutmut_31": "the same unreachable assertion's text",
    },
    "teeth": {
        **{
            f"x__verdict__mutmut_{n}": "d == 0 never reaches the naming (abs(d) > tol >= 0): '<' and '<=' agree"
            for n in (151, 172, 201, 221)
        },
        "x__verdict__mutmut_30": "the first shift (s = 0) always replaces the initial best_s",
        "x__verdict__mutmut_28": "n % 361 instead of n % 360 moves a notch by 1 deg per turn: it lands on "
        "another grid position only for notches given more than 15 turns (5400 deg) away",
        **{
            f"x__verdict__mutmut_{n}": "the count defect is unreachable: a validated nominal has tooth_count = "
            "positions - notches, so without missing or extra teeth the count always matches"
            for n in range(234, 244)
        },
    },
    "anyfeed": {
        "xǁAnyfeedFeederǁ_failed__mutmut_45": "the latched fault's text without the `if main.code` choice: every "
        "failure that needs a reset comes from a reply token, so main.code is always set there",
    },
    "vplus": {
        **{
            f"xǁWorkspaceEnvelopeǁviolation__mutmut_{n}": "zip without strict=True: a Pose always has the 6 "
            "fields named"
            for n in (3, 6)
        },
        **{
            f"xǁStateReplyǁto_state__mutmut_{n}": "a missing err field read as None instead of '': both give "
            "error_code None"
            for n in (31, 33)
        },
        **{
            f"xǁVPlusRobotǁ_raise_error__mutmut_{n}": "split/rsplit variants of the code: a parsed code holds at "
            "most one ':' (_CODE_RE), so the part before it is the same"
            for n in (6, 7, 9)
        },
        **{
            f"xǁVPlusRobotǁ_mark_unknown__mutmut_{n}": "_last_state is written here but only read on the legacy "
            "path right after it is set again"
            for n in (10, 11, 12)
        },
    },
    "modbus_io": {
        "xǁModbusCellIOǁ_ensure_connected__mutmut_22": "ok = None instead of False after a failed connect: "
        "only `not ok` is read",
        "xǁModbusCellIOǁ_request__mutmut_36": "getattr default None instead of 0: `None or 0` is 0",
        "xǁModbusCellIOǁ_read_bits__mutmut_45": "`<=` instead of `<`: pymodbus returns whole bytes of bits and a "
        "run holds at most 6 signals, so a full reply always has more bits than asked",
    },
    "workflow": {
        **{
            f"xǁWorkflowǁ__init____mutmut_{n}": "decision, target and last_feeder_action start as '' instead of "
            "None: each is written before it is read (seen() sets decision and target, and Starting resets "
            "them; last_feeder_action is only compared with `is Action.DISPENSE`)"
            for n in (9, 11, 20)
        },
        "xǁWorkflowǁ__init____mutmut_21": "stopping starts as None instead of False: only its truth is read",
        **{
            f"xǁWorkflowǁ{name}": "decision or target left as '' instead of None after the washer is picked, "
            "fed or faulted: the step is identify/inspect then, and seen() writes both before a feed or pick "
            "step reads them"
            for name in ("picked__mutmut_9", "picked__mutmut_10", "fed__mutmut_19", "failed__mutmut_1")
        },
        "xǁWorkflowǁseen__mutmut_13": "last_feeder_action '' instead of None: only compared with "
        "`is Action.DISPENSE`",
        "xǁWorkflowǁnext_action__mutmut_55": "the InFlight's target is never read (the Pick action carries it; "
        "a restored washer has None)",
        "xǁWorkflowǁ_deliver__mutmut_14": "the delivered washer's intent '' instead of None: the washer leaves "
        "the memory on the next line and nothing reads its intent",
        **{
            f"xǁWorkflowǁreconcile__mutmut_{n}": "the found washer's held flag: _confirm_pick sets held = True on "
            "the next line"
            for n in (8, 11, 12)
        },
        "xǁWorkflowǁstarved_probe__mutmut_4": "FeederCounts(total=0) is its default",
        "xǁWorkflowǁanswer__mutmut_8": "pop(slot) without a default: a question's slot is always uncertain until "
        "it is answered, and answering removes the question",
        "xǁWorkflowǁanswer__mutmut_10": "the bin's uncertain part '' instead of None: only its truth is read",
    },
    "trace": {
        **{
            f"xǁTraceDBǁnew_part__mutmut_{n}": "the taken check without `part_id == part_id`: a part id is "
            "'<lot>-<digits>' split at its last '-', so an equal id has the same lot and number, which the "
            "(lot, n) clause finds"
            for n in (42, 44)
        },
        "xǁTraceDBǁphysical_state__mutmut_7": "the pallet in place without ordering: load_pallet removes every "
        "pallet in place before it inserts one, so at most one row has no t_removed",
        "xǁTraceDBǁintend__mutmut_43": "detail None stored as JSON 'null' instead of NULL: both read back as None",
        "xǁTraceDBǁempty_reject_bin__mutmut_8": "the emptied bin's count NULL instead of '0': every reader takes "
        "`int(value or 0)`",
        "xǁTraceDBǁempty_reject_bin__mutmut_18": "operator_action's detail defaults to None",
        **{
            f"xǁTraceDBǁmax_part_number__mutmut_{n}": "rsplit without a limit, or with limit 2, still ends with "
            "the text after the last '-'"
            for n in (27, 32)
        },
    },
}


@dataclass
class Score:
    name: str
    killed: int = 0
    survived: list[str] = field(default_factory=list)
    equivalent: list[str] = field(default_factory=list)
    other: dict[str, int] = field(default_factory=dict)  # timeout, no tests, suspicious, ...
    seconds: float = 0.0

    @property
    def total(self) -> int:
        return self.killed + len(self.survived)

    @property
    def ratio(self) -> float:
        return self.killed / self.total if self.total else 1.0

    def line(self) -> str:
        extra = ", ".join(f"{k} {v}" for k, v in sorted(self.other.items()))
        return (
            f"{self.name:10s} killed {self.killed}/{self.total} non-equivalent = {100 * self.ratio:5.1f} %"
            f"  ({len(self.equivalent)} equivalent excluded{', ' + extra if extra else ''})  {self.seconds:.0f} s"
        )


def _copy(dst: Path) -> None:
    if dst.exists():
        shutil.rmtree(dst)

    def ignore(_dir: str, names: list[str]) -> set[str]:
        return {n for n in names if n in SKIP_DIRS or n.endswith(".pyc")}

    dst.mkdir(parents=True)
    for name in (*PACKAGES, "tests", "pyproject.toml", "README.md"):
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dst / name, ignore=ignore)
        elif src.exists():
            shutil.copy2(src, dst / name)


def _toml_list(values: tuple[str, ...] | list[str]) -> str:
    return "[" + ", ".join('"' + v.replace('"', '\\"') + '"' for v in values) + "]"


def _configure(root: Path, module: Module) -> None:
    text = (root / "pyproject.toml").read_text()
    text += (
        "\n[tool.mutmut]\n"
        f"source_paths = {_toml_list(list(PACKAGES[:4]))}\n"
        f"only_mutate = {_toml_list([module.path])}\n"
        f"pytest_add_cli_args_test_selection = {_toml_list(module.tests)}\n"
        'pytest_add_cli_args = ["-p", "no:cacheprovider", "-x", "-q"]\n'
        "also_copy = ['recipes', 'cells']\n"
    )
    (root / "pyproject.toml").write_text(text)


def _mutmut(root: Path, *args: str, log=None) -> subprocess.CompletedProcess:
    exe = Path(sys.executable).with_name("mutmut")
    env = {k: v for k, v in os.environ.items() if k != "CI"}
    env["PYTHONDONTWRITEBYTECODE"] = "1"
    return subprocess.run(
        [str(exe), *args],
        cwd=root,
        env=env,
        text=True,
        stdout=log or subprocess.PIPE,
        stderr=subprocess.STDOUT,
    )


_RESULT_RE = re.compile(r"^\s*(\S+): (\w[\w ]*)$")


def run_module(name: str) -> Score:
    module = MODULES[name]
    root = OUT / name
    _copy(root)
    _configure(root, module)
    t0 = time.monotonic()
    stem = module.path.removesuffix(".py").replace("/", ".")
    # only the scored functions' mutants are run (mutmut takes name patterns); the rest are not generated
    # into the run at all, which keeps a large file's run to its scored part
    patterns = [f"{stem}.{p}__mutmut_*" for f in module.functions for p in (f"x_{f}", f"xǁ*ǁ{f}")]
    with (root / "mutmut.log").open("w") as log:
        _mutmut(root, "run", "--max-children", "1", *patterns, log=log)
    score = Score(name, seconds=time.monotonic() - t0)
    listing = _mutmut(root, "results", "--all", "true").stdout
    equivalent = EQUIVALENT.get(name, {})
    for line in listing.splitlines():
        m = _RESULT_RE.match(line)
        if m is None or not m.group(1).startswith(stem + "."):
            continue
        mutant, status = m.group(1), m.group(2).strip()
        func = mutant[len(stem) + 1 :].split("__mutmut_")[0]
        if module.functions and not any(func == f"x_{f}" or func.endswith(f"ǁ{f}") for f in module.functions):
            continue
        short = mutant[len(stem) + 1 :]
        if short in equivalent:
            score.equivalent.append(short)
        elif status == "killed":
            score.killed += 1
        elif status in ("survived", "no tests"):  # a mutant no test runs is not killed either
            score.survived.append(short)
        else:
            score.other[status] = score.other.get(status, 0) + 1
    return score


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/mutation.py", description=__doc__.split("\n\n")[0])
    p.add_argument("modules", nargs="*", help=f"modules to run (default: all of {', '.join(MODULES)})")
    p.add_argument("--list", action="store_true", help="print the module -> tests mapping and exit")
    args = p.parse_args(argv)
    unknown = [m for m in args.modules if m not in MODULES]
    if unknown:
        print(f"mutation: unknown module {unknown[0]!r} (known: {', '.join(MODULES)})", file=sys.stderr)
        return 2
    if args.list:
        for name, m in MODULES.items():
            only = f" [{', '.join(m.functions)}]" if m.functions else ""
            print(f"{name:10s} {m.path}{only}  <-  {' '.join(m.tests)}")
        return 0
    ok = True
    for name in args.modules or list(MODULES):
        score = run_module(name)
        print(score.line(), flush=True)
        for mutant in score.survived:
            print(f"    survived  {mutant}")
        ok &= score.ratio >= TARGET
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
