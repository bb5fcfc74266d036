"""Mutation testing of the compiled vision loops (vision/_kernels.c), which mutmut cannot mutate: one operator at a time.

The mutants are the small slips a C programmer makes: a comparison's boundary or sense (``<`` ``<=``, ``>``
``>=``, ``==`` ``!=``), ``&&`` for ``||`` and back, a binary ``+`` for ``-`` and back (``+=`` / ``-=`` too), and an
integer or floating constant one more or one less. Comments, strings and preprocessor lines are not touched.
Each mutant is compiled into a scratch copy of the repository (``out/mutation/c_kernels/``) with the flags of
setup.py but ``-O1`` (four times faster to compile than ``-O3``; neither allows ``-ffast-math``, so the two
round the same) and the kernel tests are run against it, with ``-x``, in a child forked from a process that
has imported numpy, OpenCV, scikit-learn and pytest already (so a mutant costs its compile and its tests, not
their imports). A mutant is killed when a test fails or the tests crash (a segfault is behaviour a test
saw); one that runs three times as long as the unmutated tests (and 10 s more) is counted apart, like
mutmut's timeouts. A mutant that does not
compile is no mutant. A mutant whose compiled library is byte for byte the one the source gives is
equivalent by construction (the compiler removed the difference, or the code is in a preprocessor branch
not taken here: the non-SSE2 ``next_byte``); the rest of the equivalent mutants are listed in
``EQUIVALENT`` with the reason.

Usage (from the repository):
    nice -n 10 .venv/bin/python scripts/mutation_c.py               # every scored function's mutants
    nice -n 10 .venv/bin/python scripts/mutation_c.py --list        # the mutants (id, function, line, change)
    nice -n 10 .venv/bin/python scripts/mutation_c.py --survivors   # the last run's survivors again
    nice -n 10 .venv/bin/python scripts/mutation_c.py --show 17     # one mutant's line, before and after
Exit 0 when the score reaches mutation.TARGET, 1 otherwise.
"""

from __future__ import annotations

import argparse
import bisect
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import sysconfig
import time
from dataclasses import dataclass
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from mutation import OUT, REPO, TARGET, Score, _copy  # noqa: E402

SOURCE = "vision/_kernels.c"
ROOT = OUT / "c_kernels"
#: The unmutated tests' limit; a mutant's is three times what they took (and 10 s more).
TIMEOUT_S = 300.0
#: The flags of setup.py (no fused multiply-adds) at -O1; -fno-ident keeps the library free of anything but code.
CFLAGS = ("-O1", "-ffp-contract=off", "-fPIC", "-shared", "-fno-ident")

K = "tests/test_vision_kernels.py::test_"
F = "tests/test_vision_fast_path.py::test_"
P = "tests/test_fast_proba.py::test_"
#: every kernel's buffer-size checks (the fast path's test of them comes first in every group)
_REFUSE = (F + "the_compiled_loops_refuse_buffers_that_do_not_match_their_shape",)
_FIT = (
    *_REFUSE,
    K + "a_sample_exactly_at_the_threshold_or_at_the_top_grey_level_is_at_or_below_it",
    K + "the_fit_refuses_more_samples_than_its_int16_indices_hold_before_sizing_anything",
    K + "the_centre_fit_takes_the_radii_the_reference_takes",
    K + "a_threshold_outside_the_grey_levels_marks_what_the_reference_marks",
    K + "the_centre_fit_equals_the_reference_for_thresholds_outside_the_grey_levels",
    F + "the_centre_fit_is_close_to_the_reference_also_at_the_image_border",
    K + "the_centre_fit_equals_the_reference_on_random_frames",
    F + "identify_is_close_to_the_reference_on_rendered_frames",
    F + "identify_is_close_to_the_reference_on_the_real_feeder_images",
)
_COMPONENTS = (
    *_REFUSE,
    K + "components_are_numbered_by_their_first_2x2_block_not_their_first_pixel",
    K + "a_mask_of_another_dtype_is_foreground_where_it_is_non_zero",
    K + "the_component_table_of_masks_with_the_most_runs",
    K + "the_component_table_equals_opencv_on_arbitrary_small_masks",
    F + "the_component_table_equals_opencvs_statistics",
    F + "wrapped_components_equal_the_reference_on_random_masks",
    K + "a_mask_with_more_pixels_than_an_int32_area_holds_is_refused",
)
#: C function -> the tests that cover it (pytest node ids, the quickest first; run with -x).
TESTS: dict[str, tuple[str, ...]] = {
    **dict.fromkeys(
        (
            "select_k",
            "quantile_finite",
            "rank_u8",
            "solve4",
            "crossing",
            "edge_pass",
            "at_or_below",
            "check_len",
            "samples_inside",
            "fit_concentric",
        ),
        _FIT,
    ),
    **dict.fromkeys(("find_root", "unite", "next_byte", "comp_order", "component_table"), _COMPONENTS),
    "block_mean4": (
        *_REFUSE,
        K + "block_means_take_the_smallest_image_round_half_to_even_and_refuse_sizes_one_off",
        K + "block_means_refuse_what_opencvs_area_downscale_refuses",
        F + "block_means_equal_opencv_area_downscale",
    ),
    "polar_maps": (
        *_REFUSE,
        K + "polar_maps_take_empty_and_exact_outputs_and_refuse_a_float_more_or_less",
        F + "polar_maps_are_the_numpy_float32_arithmetic_bit_for_bit",
        F + "radius_major_rays_are_the_samples_of_unwrap_stack",
        K + "sizes_whose_byte_count_overflows_are_refused_not_written_past",
    ),
    "forest_leaves": (
        P + "the_walk_takes_every_node_index_and_feature_up_to_its_bound_and_refuses_one_beyond",
        P + "the_walk_refuses_arrays_that_do_not_describe_a_forest",
        P + "a_missing_value_goes_where_the_tree_sends_it",
        P + "the_walk_equals_the_trees_on_arbitrary_rows",
        P + "the_forest_as_arrays_equals_scikit_learn_bit_for_bit",
        P + "the_one_tree_as_arrays_equals_scikit_learn_bit_for_bit",
        "tests/test_fast_proba.py",
    ),
}
#: The functions scored by default: the forest walk, the block means, the polar maps and the centre fit's
#: thresholds, edge pass and order statistics. Left to a longer run (``--functions``): the component table and
#: its union-find and byte scan (203 mutants), the centre fit's body (479) and its crossing, ray bounds and
#: 4 x 4 solve (131).
SCORED = (
    "forest_leaves",
    "block_mean4",
    "polar_maps",
    "at_or_below",
    "check_len",
    "edge_pass",
    "rank_u8",
    "quantile_finite",
    "select_k",
)

#: Mutants excluded from the score because no behaviour can tell them apart, with the reason (by mutant key:
#: ``<function>:<line>:<column>:<change>``, stable while the line is not edited).
EQUIVALENT: dict[str, str] = {
    **{
        f"quantile_finite:{key}": "the clamp of the quantile's index, or its bound: q is in [0, 1], so "
        "floor(q (count - 1)) is already in [0, count - 1] and the clamp never changes it"
        for key in (
            "64:13:0->1",
            "65:11:>->>=",
            "65:19:-->+",
            "65:21:1->2",
            "65:21:1->0",
            "66:19:-->+",
            "66:21:1->2",
            "66:21:1->0",
        )
    },
    **{
        f"rank_u8:{key}": "the histogram walk's bound, or the value after it: the counts sum to n > mid, so the "
        "walk returns by grey level 255 at the latest and the return after it is never reached"
        for key in ("78:23:<-><=", "78:25:256->257", "78:25:256->255", "83:12:255->256", "83:12:255->254")
    },
    "rank_u8:73:14:256->257": "a histogram of 257 counts instead of 256: the one more is never used",
    **{
        f"block_mean4:682:{col}:4->3": "a side of 3 let past the 'at least 4' test: 3 % 4 refuses it next"
        for col in (13, 22)
    },
    "forest_leaves:834:36:<-><=": "one more lane group at i0 == n: it holds m = 0 rows, so it walks nothing",
    "forest_leaves:835:40:<-><=": "the rows of the last lane group with '<=': at n - i0 == FOREST_LANES both "
    "give FOREST_LANES",
    "forest_leaves:801:14:0->1": "the out check by division skipped for one tree: for T = 1 it says what the "
    "next check says (ob.len / 8 != n exactly when ob.len != 8 n, or ob.len is no multiple of 8)",
    "select_k:26:15:<-><=": "the selection loop once more over a range of one element (lo == hi): its pass "
    "swaps the element with itself and leaves k outside [lo, hi], so the break ends it with v[k] the same",
    "at_or_below:162:16:0.0f->-1.0f": "a threshold in [-1, 0) taken on to the floor: floorf gives -1, what the "
    "early return gives",
    "at_or_below:163:17:1->2": "-2 instead of -1 for no sample: no uint8 sample is <= either",
    "at_or_below:164:11:>=->>": "a threshold of exactly 255 taken on to the floor: floorf(255) is 255",
    "at_or_below:164:14:255.0f->256.0f": "a threshold in [255, 256) taken on to the floor: floorf gives 255 too",
    "at_or_below:165:16:255->256": "256 instead of 255 for the top: every uint8 sample is <= both",
    "check_len:174:17:1->2": "-2 instead of -1 for a wrong length: the callers only ask whether it is non-zero",
    **{
        f"edge_pass:149:{col}": "k_bright compared '<= 0' or '< 1' instead of '< 0': it is never 0, since at k = 0 "
        "the previous samples are the row itself, where no sample turns bright after a dark one"
        for col in ("81:<-><=", "83:0->1")
    },
}

_SWAPS = {
    "<": "<=",
    "<=": "<",
    ">": ">=",
    ">=": ">",
    "==": "!=",
    "!=": "==",
    "&&": "||",
    "||": "&&",
    "+": "-",
    "-": "+",
    "+=": "-=",
    "-=": "+=",
}
_TOKEN = re.compile(
    r"(?P<num>(?:0[xX][0-9a-fA-F]+|\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?)[uUlLfF]*)"
    r"|(?P<id>[A-Za-z_]\w*)"
    r"|(?P<op><<=|>>=|->|\+\+|--|<<|>>|<=|>=|==|!=|&&|\|\||\+=|-=|\*=|/=|%=|&=|\|=|\^=|[-+*/%<>=!&|^~?:;,.()\[\]{}])"
)
_TYPES = re.compile(
    r"^\s*(const\s+)?(u?int\d+_t|int|double|float|unsigned|size_t|Py_ssize_t|char|long long)\s*\*?\s*$"
)
_KEYWORDS = {"return", "case", "sizeof", "if", "while", "for", "else"}


@dataclass(frozen=True)
class Mutant:
    id: int
    function: str
    line: int
    col: int
    start: int  # offset in the source
    old: str
    new: str

    @property
    def key(self) -> str:
        return f"{self.function}:{self.line}:{self.col}:{self.old}->{self.new}"


def _blank(text: str) -> str:
    """The source with comments, string and character literals and preprocessor lines replaced by spaces
    (newlines kept): what is left is the code the mutants may change, at the same offsets."""
    out = list(text)
    i, n = 0, len(text)
    at_line_start = True
    while i < n:
        c = text[i]
        if at_line_start and text[i:].lstrip(" \t").startswith("#"):
            j = i
            while j < n and not (text[j] == "\n" and text[j - 1] != "\\"):
                j += 1
            for k in range(i, j):
                out[k] = " "
            i = j
            continue
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
        elif text.startswith("/*", i):
            j = text.index("*/", i) + 2
        elif c in "\"'":
            j = i + 1
            while text[j] != c:
                j += 2 if text[j] == "\\" else 1
            j += 1
        else:
            at_line_start = c == "\n" or (at_line_start and c in " \t")
            i += 1
            continue
        for k in range(i, j):
            if out[k] != "\n":
                out[k] = " "
        i = j
    return "".join(out)


def _functions(code: str) -> list[tuple[int, int, str]]:
    """(start, end, name) of each top-level function body: the identifier before the '(' of its header."""
    spans, depth, start, name = [], 0, 0, ""
    for m in re.finditer(r"[{}]", code):
        if m.group() == "{":
            if depth == 0:
                header = code[max(0, m.start() - 400) : m.start()]
                found = re.findall(r"([A-Za-z_]\w*)\s*\(", header)
                name = found[-1] if found and header.rstrip().endswith(")") else ""
                start = m.start()
            depth += 1
        else:
            depth -= 1
            if depth == 0 and name:
                spans.append((start, m.end(), name))
    return spans


def _constant(text: str) -> list[str]:
    """The constant one more and one less, in the same notation's type (a suffix kept)."""
    m = re.fullmatch(r"(0[xX][0-9a-fA-F]+|[\d.eE+-]+)([uUlLfF]*)", text)
    if m is None:
        return []
    body, suffix = m.groups()
    if body.lower().startswith("0x"):
        value = int(body, 16)
        return [f"{value + 1:#x}{suffix}"] + ([f"{value - 1:#x}{suffix}"] if value else [])
    if re.fullmatch(r"\d+", body):
        value = int(body)
        return [f"{value + 1}{suffix}"] + ([f"{value - 1}{suffix}"] if value else [])
    value = float(body)
    return [f"{value + 1!r}{suffix}", f"{value - 1!r}{suffix}"]


def mutants(text: str) -> list[Mutant]:
    code = _blank(text)
    spans = _functions(code)
    line_starts = [0] + [m.end() for m in re.finditer("\n", text)]
    out: list[Mutant] = []
    for start, end, name in spans:
        prev_kind, prev_text, prev_end = "", "", 0
        for m in _TOKEN.finditer(code, start, end):
            kind, tok = m.lastgroup, m.group()
            changes: list[str] = []
            if kind == "num":
                changes = _constant(tok)
            elif kind == "op" and tok in _SWAPS:
                # + and - only where they are binary: after an operand, not after an operator, a keyword
                # or a cast "(float)-x"
                cast = prev_text == ")" and _TYPES.match(
                    code[_last_open(code, prev_end - 1) + 1 : prev_end - 1]
                )
                binary = tok not in ("+", "-") or (
                    (prev_kind == "id" and prev_text not in _KEYWORDS)
                    or prev_kind == "num"
                    or prev_text == "]"
                    or (prev_text == ")" and not cast)
                )
                if binary:
                    changes = [_SWAPS[tok]]
            for new in changes:
                pos = m.start()
                line = bisect.bisect_right(line_starts, pos) - 1
                out.append(Mutant(len(out), name, line + 1, pos - line_starts[line] + 1, pos, tok, new))
            prev_kind, prev_text, prev_end = kind, tok, m.end()
    return out


def _last_open(code: str, close: int) -> int:
    depth = 0
    for i in range(close - 1, -1, -1):
        if code[i] == ")":
            depth += 1
        elif code[i] == "(":
            if depth == 0:
                return i
            depth -= 1
    return 0


def _apply(text: str, m: Mutant) -> str:
    assert text[m.start : m.start + len(m.old)] == m.old
    return text[: m.start] + m.new + text[m.start + len(m.old) :]


def _compile(src: Path, dst: Path) -> bool:
    include = sysconfig.get_paths()["include"]
    done = subprocess.run(
        ["gcc", *CFLAGS, f"-I{include}", str(src), "-o", str(dst)], capture_output=True, text=True
    )
    return done.returncode == 0


def _preload() -> None:
    """What every kernel test imports, imported once in this process, so that each forked child has it."""
    import cv2  # noqa: F401
    import hypothesis  # noqa: F401
    import numpy  # noqa: F401
    import pytest  # noqa: F401
    import scipy.ndimage  # noqa: F401
    import sklearn.ensemble  # noqa: F401
    import sklearn.linear_model  # noqa: F401

    assert "vision" not in sys.modules, "the scratch copy's vision must be the first one imported"


def _run_tests(root: Path, args: tuple[str, ...], timeout_s: float) -> str:
    """Run the tests in a forked child against the scratch copy: 'killed', 'survived' or 'timeout'."""
    pid = os.fork()
    if pid == 0:  # the child: the scratch copy's packages first on the path
        try:
            os.setpgrp()  # its own process group: a timeout ends the tests' own children too
            os.chdir(root)
            # the real images beside the repository, not beside the scratch copy
            os.environ.setdefault("CELL_REAL_DATA_DIR", str(REPO.parent / "shared" / "data" / "real"))
            sys.path.insert(0, str(root))
            sys.path.insert(0, str(root / "tests"))
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, 1)
            os.dup2(devnull, 2)
            import pytest

            code = pytest.main([*args, "-x", "-q", "-p", "no:cacheprovider", "-W", "ignore"])
        except BaseException:  # noqa: BLE001 - any failure of the child is a failed test run
            code = 3
        os._exit(int(code))
    deadline = time.monotonic() + timeout_s
    while True:
        done, status = os.waitpid(pid, os.WNOHANG)
        if done:
            break
        if time.monotonic() > deadline:
            os.killpg(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            return "timeout"
        time.sleep(0.02)
    if os.WIFSIGNALED(status):
        return "killed"  # a crash under the tests
    return "survived" if os.WEXITSTATUS(status) == 0 else "killed"


def _prepare(fresh: bool) -> tuple[Path, Path]:
    if fresh or not (ROOT / SOURCE).exists():
        _copy(ROOT)
        shutil.copy2(REPO / "setup.py", ROOT / "setup.py")
    else:  # the tests as they are now
        shutil.copytree(REPO / "tests", ROOT / "tests", dirs_exist_ok=True)
    src = ROOT / SOURCE
    suffix = sysconfig.get_config_var("EXT_SUFFIX")
    lib = ROOT / "vision" / f"_kernels{suffix}"
    return src, lib


def run(selected: list[Mutant], text: str, *, previous: dict[str, str]) -> dict[str, str]:
    src, lib = _prepare(fresh=not previous)
    for stale in (ROOT / "vision").glob("_kernels*.so"):
        stale.unlink()
    src.write_text(text)
    if not _compile(src, lib):
        raise SystemExit(f"mutation_c: {SOURCE} does not compile with {' '.join(CFLAGS)}")
    reference = lib.read_bytes()
    _preload()
    wanted = {TESTS[m.function] for m in selected if m.function in TESTS}
    timeout_s: dict[tuple[str, ...], float] = {}
    for args in sorted(wanted):
        t = time.monotonic()
        if _run_tests(ROOT, args, TIMEOUT_S) != "survived":
            raise SystemExit(f"mutation_c: the unmutated kernels fail {' '.join(args)} in {ROOT}")
        # a mutant that takes three times as long (and 10 s more) loops: a load spike is not that
        timeout_s[args] = 3 * (time.monotonic() - t) + 10
    results = dict(previous)
    t0 = time.monotonic()
    for k, m in enumerate(selected, 1):
        src.write_text(_apply(text, m))
        if not _compile(src, lib):
            status = "no compile"
        elif lib.read_bytes() == reference:
            status = "same code"
        elif m.function not in TESTS:
            status = "no tests"
        else:
            status = _run_tests(ROOT, TESTS[m.function], timeout_s[TESTS[m.function]])
        results[m.key] = status
        print(f"[{k}/{len(selected)} {time.monotonic() - t0:.0f} s] {status:10s} {m.key}", flush=True)
    src.write_text(text)
    _compile(src, lib)
    (ROOT / "results.json").write_text(json.dumps(results, indent=1, sort_keys=True))
    return results


def score(results: dict[str, str], seconds: float) -> Score:
    s = Score("c_kernels", seconds=seconds)
    for key, status in sorted(results.items()):
        if key in EQUIVALENT or status == "same code":
            s.equivalent.append(key)
        elif status == "killed":
            s.killed += 1
        elif status in ("survived", "no tests"):
            s.survived.append(key)
        elif status != "no compile":
            s.other[status] = s.other.get(status, 0) + 1
    return s


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="scripts/mutation_c.py", description=__doc__.split("\n\n")[0])
    p.add_argument("--list", action="store_true", help="print the mutants and exit")
    p.add_argument("--survivors", action="store_true", help="rerun only the last run's survivors")
    p.add_argument("--show", type=int, metavar="ID", help="print one mutant's line before and after")
    p.add_argument("--functions", nargs="*", default=list(SCORED), help="C functions whose mutants run")
    args = p.parse_args(argv)
    text = (REPO / SOURCE).read_text()
    every = [m for m in mutants(text) if m.function in args.functions]
    if args.list:
        for m in every:
            print(f"{m.id:4d} {m.key}")
        return 0
    if args.show is not None:
        m = next((m for m in every if m.id == args.show), None)
        if m is None:
            print(f"mutation_c: no mutant {args.show}", file=sys.stderr)
            return 2
        line = text.splitlines()[m.line - 1]
        print(
            f"{SOURCE}:{m.line}:{m.col} in {m.function}\n- {line}\n+ {_apply(text, m).splitlines()[m.line - 1]}"
        )
        return 0
    previous: dict[str, str] = {}
    selected = every
    if args.survivors:
        path = ROOT / "results.json"
        if not path.is_file():
            print(f"mutation_c: no earlier run in {ROOT} to take the survivors of", file=sys.stderr)
            return 2
        previous = json.loads(path.read_text())
        last = score(previous, 0.0)
        selected = [m for m in every if m.key in set(last.survived)]
    t0 = time.monotonic()
    results = run(selected, text, previous=previous)
    s = score({k: v for k, v in results.items() if k.split(":")[0] in args.functions}, time.monotonic() - t0)
    print(s.line())
    for key in s.survived:
        print(f"    survived  {key}")
    return 0 if s.ratio >= TARGET else 1


if __name__ == "__main__":
    sys.exit(main())
