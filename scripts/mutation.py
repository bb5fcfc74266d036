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
    .venv/bin/python scripts/mutation.py --survivors trace_mark  # after adding tests: the survivors again
Exit 0 when every chosen module reaches ``TARGET``, 1 otherwise. The survivors are printed by name; show one
with ``cd out/mutation/<name> && ../../../.venv/bin/mutmut show <mutant>``.
"""

from __future__ import annotations

import argparse
import contextlib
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
    server: bool = (
        False  # one throwaway PostgreSQL server for the whole run, not one per mutant (CELL_TEST_PG_SERVER)
    )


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
    # what decides where a washer is and which number it gets (TraceDB's jobs, one file each since the split);
    # the engine, schema, spool and field plumbing are exercised by every test of these files, their mutants
    # mostly crash it
    **{
        name: Module(
            path,
            (
                "tests/test_trace_report.py",
                "tests/test_trace_plant.py",
                "tests/test_trace_physical.py",
                "-m",
                "not slow",
                "-k",
                "not postgresql",
            ),
            functions=functions,
        )
        for name, path, functions in (
            ("trace_parts", "cell/trace/parts.py", ("new_part", "reconcile", "max_part_number")),
            (
                "trace_physical",
                "cell/trace/physical.py",
                (
                    "physical_state",
                    "load_pallet",
                    "intend",
                    "settle_intent",
                    "answer_uncertain",
                    "empty_reject_bin",
                    "_bin_add",
                    "_occupy",
                ),
            ),
            ("trace_lots", "cell/trace/lots.py", ("reopen_lot",)),
            ("trace_events", "cell/trace/events.py", ("clear_alarm",)),
            ("trace_records", "cell/trace/records.py", ("summarize_parts",)),
        )
    },
    "cell_lock": Module(
        "cell/cell_lock.py",
        (
            "tests/test_cell_lock.py",
            "tests/test_one_controller.py",
            "-m",
            "not slow",
            "-k",
            "not advisory_lock and not two_cell_runs",
        ),
        # the OS lock, who is named as holder, the lease a reader sees and the offline refusal; the server's
        # advisory lock needs PostgreSQL, the heartbeat thread is timing and release/_open_lease are plumbing
        # every test runs: left to a longer run (~8 mutants a minute on the shared machine)
        functions=("lock_path", "_read_holder", "_busy", "_lock_file", "offline_action", "controller_lease"),
    ),
    "hmi_security": Module(
        "cell/hmi/security.py",
        (
            "tests/test_hmi_security.py",
            "tests/test_hmi_limits.py::test_redirects_go_to_the_hmi_s_own_pages",
            "tests/test_packtags.py::test_same_origin_rule",
        ),
        # the served-cell tests (test_hmi_limits, test_packtags_servers) check the same rules over HTTP at
        # seconds a test; these unit tests decide each rule in milliseconds
    ),
    "fault_judge": Module(
        "cell/faults/matrix.py",
        ("tests/test_fault_plan.py",),
        # whether a row passes: the alarm it needs, twin against trace place by place and slot by slot
        functions=("alarm_matches", "same_slots", "judge", "places_text"),
    ),
    "modbus_gate": Module(
        "cell/packtags/modbus_server.py",
        (
            "tests/test_modbus_gate.py",
            "tests/test_packtags_servers.py::test_modbus_write_gate_by_client_address_and_by_every_register",
        ),
        # who may write which registers (every register of a block) and what an accepted write acts on; the
        # command handshake is mbpoll's test (30 s), left to a longer run
        functions=("write_refusal", "_action"),
    ),
    "trace_mark": Module(
        "cell/trace/mark.py",
        ("tests/test_trace_mark.py", "tests/test_trace_durable.py", "-m", "not slow", "-k", "mark or behind"),
        # which slot is read, when a trace is behind its mark, and the start check; db_mark (its reads and
        # the kept count of occupied slots) and MarkFile.write are run by every test of the file, left to a
        # longer run
        functions=("read_mark", "behind", "check"),
    ),
    "interlocks": Module(
        "cell/core/interlocks.py",
        ("tests/test_interlocks.py", "-m", "not slow", "-k", "not mid_lot and not lot_does_not_start"),
        # which inputs open which interlock, when a motion or a command is refused, the reaction per state
        functions=(
            "stale_groups",
            "robot_values",
            "evaluate",
            "motion_refusal",
            "command_refusal",
            "respond",
            "_alarms",
            "motion_read_ages",
            "trip_for_fault",
        ),
    ),
    "interlock_monitor": Module(
        "cell/interlock_monitor.py",
        (
            "tests/test_interlocks.py",
            "tests/test_runner_devices.py",
            "-m",
            "not slow",
            "-k",
            "not mid_lot and not lot_does_not_start",
        ),
        # the fresh read before a motion, the edges, the guard's refusal and the input tap (the supervisor's
        # reactions are the lot tests', minutes each: left to a longer run)
        # __call__: the guard's and the tap's hooks (cell.device_calls sends every device command through them)
        functions=("fresh", "_update", "check_motion", "__call__"),
    ),
    "qualify_gate": Module(
        "vision/orientation.py",
        ("tests/test_classifier_choice.py",),
        # the model's qualification gate: the worst-fold statistics, the pick counts at a threshold, the
        # threshold tuned on the folds and the gate's criteria (the choice is vision/choice.py's rule now)
        functions=("fold_summary", "_counts", "pick_outcome", "tune_threshold", "gate_checks"),
    ),
    "image_header": Module(
        "vision/imageio.py",
        ("tests/test_input_limits.py",),
        # the size read from an image's header and the pixel limit checked before decoding
        # (the JPEG and TIFF walkers, 141 mutants, are left to a longer run)
        functions=("_pnm_size", "image_size_from_header", "check_image_header"),
    ),
    "lot_id": Module("cell/cli/argtypes.py", ("tests/test_input_limits.py",), functions=("lot_id",)),
    "trace_forwarder": Module(
        "cell/trace/sync.py",
        (
            "tests/test_trace_forwarder.py",
            "tests/test_trace_plant.py::test_a_cell_starts_with_the_server_away",
        ),
        # the plant forwarder: applying a batch, the server's mark, one send (a failed commit keeps the
        # batch), the start's choice between spool and server, the refresh from the server, the retry loop and
        # the behind report, draining. The server is not stopped for it (a deferred trigger fails its commits);
        # test_trace_plant.py's outages of the server (4 s and 2 s) and stop() (whose mutants wait out its
        # drain) are left to a longer run
        functions=(
            "apply_changes",
            "server_mark",
            "_pending",
            "_forget",
            "_local_seq",
            "send_once",
            "sync_at_start",
            "_copy_from_server",
            "_failed",
            "_run",
            "drain",
        ),
        server=True,
    ),
    "hmi_app": Module(
        "cell/hmi/app.py",
        (
            "tests/test_packtags_servers.py::test_hmi_needs_a_login_a_token_the_same_origin_and_the_operator_role",
            "tests/test_hmi_limits.py::test_logout_ends_the_session_and_redirects_stay_on_the_hmi",
        ),
        # the checks of a state-changing POST (origin, login, CSRF token, role) and logout, over HTTP
        functions=("_authorised_post", "logout"),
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
    "trace_parts": {
        **{
            f"xǁPartRecordsǁnew_part__mutmut_{n}": "the taken check without `part_id == part_id`: a part id is "
            "'<lot>-<digits>' split at its last '-', so an equal id has the same lot and number, which the "
            "(lot, n) clause finds"
            for n in (42, 44)
        },
        **{
            f"xǁPartRecordsǁnew_part__mutmut_{n}": "the lot defaults never taken from the cache (None, or the "
            "entry of lot None): the lot's row is read instead, and a lot's recipe name, digest and model "
            "version are never updated (cell/trace/lots.py writes only its end), so the defaults are the same"
            for n in (8, 9)
        },
        **{
            f"xǁPartRecordsǁnew_part__mutmut_{n}": "zip of the lot defaults with strict None, False or left "
            "out: the defaults are always the 3-tuple built above"
            for n in (49, 52, 59)
        },
        "xǁPartRecordsǁnew_part__mutmut_109": "the stale lot dropped from the cache without a default: it is in "
        "the cache at that point (read from it, or put there earlier in the call)",
        **{
            f"xǁPartRecordsǁmax_part_number__mutmut_{n}": "rsplit without a limit, or with limit 2, still ends "
            "with the text after the last '-'"
            for n in (27, 32)
        },
    },
    "trace_physical": {
        "xǁPhysicalRecordsǁphysical_state__mutmut_7": "the pallet in place without ordering: load_pallet removes "
        "every pallet in place before it inserts one, so at most one row has no t_removed",
        "xǁPhysicalRecordsǁintend__mutmut_43": "detail None stored as JSON 'null' instead of NULL: both read back "
        "as None",
        "xǁPhysicalRecordsǁempty_reject_bin__mutmut_8": "the emptied bin's count NULL instead of '0': every "
        "reader takes `int(value or 0)`",
        "xǁPhysicalRecordsǁempty_reject_bin__mutmut_18": "operator_action's detail defaults to None",
    },
    "trace_forwarder": {
        **{
            f"xǁForwarderǁ_copy_from_server__mutmut_{n}": "the spool's refresh begun as a deferred instead of an "
            "immediate SQLite transaction: its first statement is a DELETE, which takes the write lock at once "
            "either way"
            for n in (1, 2, 3, 4)
        },
        **{
            f"xǁForwarderǁ_copy_from_server__mutmut_{n}": "the upsert of spool_state's last_seq without its "
            "conflict target, or with 'KEY' / 'VALUE' for key / value: SQLite (3.35 on) takes the target as "
            "optional, the table's one unique key is `key`, and its column names are case-insensitive"
            for n in (29, 31, 34, 36)
        },
        "xǁForwarderǁ_run__mutmut_43": "'>' instead of '>=' between the time failing and behind_alarm_s: the two "
        "monotonic readings would have to differ by exactly behind_alarm_s, to the last bit",
        "xǁForwarderǁdrain__mutmut_3": "'<=' instead of '<' against drain's deadline: the same, unless a monotonic "
        "reading equals it to the last bit",
        "xǁForwarderǁdrain__mutmut_8": "drain looking every 1.05 s instead of every 0.05 s: the same answer, later; "
        "how soon is a speed, which the benchmarks measure, not a timed test",
        **{
            f"xǁForwarderǁ_failed__mutmut_{n}": "the reason of a failure whose text is empty: only DBAPIErrors reach "
            "_failed, and their text is never empty (SQLAlchemy writes the driver's error class and a link into "
            "it), so that branch and its guard's outcome never change"
            for n in (3, 14, 15)
        },
        "xǁForwarderǁ_failed__mutmut_10": "getattr(exc, 'orig') without a default: only DBAPIErrors reach _failed, "
        "and every one has orig",
        **{
            f"x_apply_changes__mutmut_{n}": "consecutive inserts not grouped into one statement (the grouping "
            "looks for 'XXinsertXX' or 'INSERT'): each goes alone, with the same rows"
            for n in (27, 28)
        },
        "x_apply_changes__mutmut_31": "inserts of two different tables grouped when their columns are the same: "
        "no trace table's columns are a subset of another's, so two tables' inserts never have the same columns",
        **{
            f"x_apply_changes__mutmut_{n}": "on a key already on the server, nothing done instead of the upsert (or "
            "an update of the key columns only, to themselves): a spooled insert meets its key there only when "
            "the change was applied before, and then the cell's mark, written in the same server transaction, "
            "filters it out; the spool itself never records an insert for a key it has (_set_state updates "
            "first)"
            for n in (45, 46, 48)
        },
        "x_apply_changes__mutmut_49": "the upsert with an empty SET where the insert gives only key columns: no "
        "spooled insert does (every table has columns beyond its key, and the spool writes them), and that "
        "clause is never reached (above)",
        "x_apply_changes__mutmut_54": "ON CONFLICT DO NOTHING without its target: PostgreSQL then skips a "
        "conflict on any key, and an insert's only conflict is its key; never reached either (above)",
        **{
            f"x_server_mark__mutmut_{n}": "the mark read FOR UPDATE also at start (lock by default, or always): "
            "that transaction only reads and ends at once, so a concurrent send waits a moment, with the same "
            "outcome"
            for n in (1, 8)
        },
        "xǁForwarderǁ_pending__mutmut_3": "the whole outbox as one batch instead of BATCH changes at most: the "
        "same changes in the same order; the batch bounds a server transaction's size, a speed matter",
        "xǁForwarderǁ_pending__mutmut_4": "the outbox read without ORDER BY seq: seq is its INTEGER PRIMARY KEY, "
        "SQLite's rowid, which a table scan follows",
        **{
            f"xǁForwarderǁ_forget__mutmut_{n}": "the outbox's delete begun as a deferred instead of an immediate "
            "SQLite transaction: its only statement is the DELETE, which takes the write lock at once either way"
            for n in (1, 2, 3, 4)
        },
    },
    "hmi_security": {
        **{
            f"xǁSessionsǁcreate__mutmut_{n}": "token_urlsafe(None) is token_urlsafe(32) (its default), and 33 "
            "bytes give a longer, no weaker, id or token that nothing reads the length of"
            for n in (2, 3, 11, 12)
        },
        **{
            f"xǁSessionsǁ{name}": "a missing cookie looked up as 'XXXX' instead of '': neither is ever a "
            "session id (token_urlsafe(32) gives 43 characters)"
            for name in ("get__mutmut_4", "drop__mutmut_5")
        },
        **{
            f"x_own_path__mutmut_{n}": "a missing Referer read as 'XX/XX', or '/' not accepted as a page: both "
            "fall back to '/', the answer for those cases"
            for n in (4, 12)
        },
    },
    "interlocks": {
        "x_robot_values__mutmut_5": "getattr default None instead of False for 'known': bool() of either is False",
    },
    "interlock_monitor": {
        **{
            f"xǁ{hook}ǁ__call____mutmut_3": "the hook drops the keyword arguments of a command that has none: "
            + why
            for hook, why in (
                ("InputTap", "cell.device_calls.IOCalls passes every I/O command's arguments by position"),
                (
                    "MotionGuard",
                    "the robot's and the feeder's commands that are no motion (connect, set_speed, pose, "
                    "state, close, halt) take no keyword argument",
                ),
            )
        },
        **{
            f"xǁInterlockMonitorǁcheck_motion__mutmut_{n}": "the refusal's detail when no interlock is open: "
            "after fresh() every input the table reads has a value (the groups come from the table), so a "
            "refusal always has trips; and with trips the detail and the trips' messages are the same text"
            for n in (28, 32, 33, 34)
        },
    },
    "qualify_gate": {
        **{
            f"x_pick_outcome__mutmut_{n}": "an unknown marked None or -2 instead of -1, or the labels as floats: the "
            "counts only ask whether a prediction is 1"
            for n in (12, 16, 20)
        },
        "x_fold_summary__mutmut_3": "no fold F: the mean and spread of an empty array instead of [nan]: NaN too",
        "xǁComparisonRowǁgate_checks__mutmut_35": "the unknown cap computed as 101 * 10 % instead of 100 * 10 %: it "
        "is only printed, rounded to a whole percent ('10 %') either way",
        "x_tune_threshold__mutmut_15": "the F term 1.0 instead of 0.0 where no part has a correct washer: whether a "
        "part has one does not depend on the threshold, so the term is the same constant for every threshold",
    },
    "hmi_app": {
        "xǁHmiAppǁ_authorised_post__mutmut_12": "headers.get('HOST'): Starlette's request headers are "
        "case-insensitive",
        "xǁHmiAppǁlogout__mutmut_16": "delete_cookie without path: Starlette's default path is '/'",
        **{
            f"xǁHmiAppǁlogout__mutmut_{n}": "the logout redirect without headers=HEADERS: those are SECURITY_HEADERS, "
            "which the Bounded layer adds to every response that lacks them"
            for n in (6, 9)
        },
    },
    "modbus_gate": {
        **{
            f"xǁPackTagsModbusǁ_action__mutmut_{n}": "zip(strict=None) or zip without strict: both are "
            "strict=False"
            for n in (29, 32)
        },
    },
    "image_header": {
        **{
            f"x__pnm_size__mutmut_{n}": "split at every '#', or at the first two, and then [0]: the text before "
            "the first '#' either way"
            for n in (10, 13)
        },
    },
    "cell_lock": {
        "x_lock_path__mutmut_8": "'X' added to the characters kept in a cell's lock file name: it is a letter, "
        "kept by isalnum() anyway",
        "xǁCellHoldǁ_lock_file__mutmut_36": "the lock file cut to 1 byte instead of 0 before the record is written "
        "over it from byte 0: the record is longer, so the file holds exactly the record",
        "x_controller_lease__mutmut_29": "an age of exactly 0.0 shown as 1.0: the reader's clock would have to "
        "equal the heartbeat to the bit (every lease is written with a heartbeat, so the age is never None)",
        "x__read_holder__mutmut_10": "4097 bytes read instead of 4096: a holder's record is a few hundred bytes "
        "(a host name is at most 255), so both read it whole",
        **{
            f"x__read_holder__mutmut_{n}": "an empty lock file parsed as 'XXnullXX' or 'NULL' instead of 'null': "
            "the parse error and the null both give 'another process'"
            for n in (12, 13)
        },
        "x_controller_lease__mutmut_15": "has_table('LEASES'): SQLite's table names are case-insensitive and "
        "the lease a reader reads is always in the local SQLite file",
    },
    "trace_mark": {
        "x_read_mark__mutmut_35": "'>=' instead of '>' between the two slots' seq: two valid slots never hold the "
        "same seq (each write takes the next seq and the other slot)",
        "x_read_mark__mutmut_15": "a slot of exactly its 8-byte head skipped at once instead of read: it has no "
        "body, so it is skipped as invalid either way",
        "x_read_mark__mutmut_16": "break instead of continue after a slot shorter than its head: the file ends "
        "there, so the next slot is empty too",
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


def _ignore(_dir: str, names: list[str]) -> set[str]:
    return {n for n in names if n in SKIP_DIRS or n.endswith(".pyc")}


def _copy(dst: Path) -> None:
    if dst.exists():
        shutil.rmtree(dst)
    ignore = _ignore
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


def run_module(name: str, *, survivors: bool = False) -> Score:
    """Run ``name`` in a fresh scratch copy; ``survivors``: in the copy of its last run, with the tests
    refreshed, only the mutants that survived there (the tests only grew, so a killed mutant stays killed)."""
    module = MODULES[name]
    root = OUT / name
    stem = module.path.removesuffix(".py").replace("/", ".")
    before: dict[str, str] = {}
    if survivors:
        if not (root / "mutants").is_dir():
            raise SystemExit(f"mutation: {name}: no earlier run in {root} to take the survivors of")
        # mutmut forgets the other mutants' results when it runs a few by name: keep them to merge
        before = _results(root, stem)
        # mutmut copies tests/ into its mutants/ at each run and collects the stats of changed test files again
        shutil.copytree(REPO / "tests", root / "tests", dirs_exist_ok=True, ignore=_ignore)
        patterns = [f"{stem}.{short}" for short in _score(name, before, 0.0).survived]
        if not patterns:
            return _score(name, before, 0.0)
    else:
        _copy(root)
        _configure(root, module)
        # only the scored functions' mutants are run (mutmut takes name patterns); the rest are not generated
        # into the run at all, which keeps a large file's run to its scored part
        patterns = [f"{stem}.{p}__mutmut_*" for f in module.functions for p in (f"x_{f}", f"xǁ*ǁ{f}")]
    t0 = time.monotonic()
    with (root / "mutmut.log").open("a" if survivors else "w") as log, _test_server(module.server):
        _mutmut(root, "run", "--max-children", "1", *patterns, log=log)
    seconds = time.monotonic() - t0
    after = _results(root, stem, merged=False)
    rerun = {p.removeprefix(stem + ".") for p in patterns} if survivors else set(after)
    merged = {**before, **{k: v for k, v in after.items() if k in rerun}}
    (root / "results.txt").write_text("".join(f"{k}: {v}\n" for k, v in sorted(merged.items())))
    return _score(name, merged, seconds)


@contextlib.contextmanager
def _test_server(wanted: bool):
    """A throwaway PostgreSQL server that every mutant's pytest run uses (tests/conftest.py), so that a
    mutant's tests do not each start one (4 s)."""
    if not wanted:
        yield
        return
    from cell.trace.pgserver import ThrowawayPostgres

    server = ThrowawayPostgres().start()
    os.environ["CELL_TEST_PG_SERVER"] = server.spec
    try:
        yield
    finally:
        del os.environ["CELL_TEST_PG_SERVER"]
        server.stop(remove=True)


def _results(root: Path, stem: str, *, merged: bool = True) -> dict[str, str]:
    """mutant (without the module's prefix) -> status, of the scratch copy's last run; ``merged``: as merged
    with the runs before it where only survivors were run (``results.txt``)."""
    path = root / "results.txt"
    text = path.read_text() if merged and path.is_file() else _mutmut(root, "results", "--all", "true").stdout
    out = {}
    for line in text.splitlines():
        m = _RESULT_RE.match(line)
        if m is not None:
            out[m.group(1).removeprefix(stem + ".")] = m.group(2).strip()
    return out


def _score(name: str, results: dict[str, str], seconds: float) -> Score:
    module = MODULES[name]
    score = Score(name, seconds=seconds)
    equivalent = EQUIVALENT.get(name, {})
    for short, status in sorted(results.items()):
        if "__mutmut_" not in short:
            continue
        func = short.split("__mutmut_")[0]
        if module.functions and not any(func == f"x_{f}" or func.endswith(f"ǁ{f}") for f in module.functions):
            continue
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
    p.add_argument(
        "--survivors",
        action="store_true",
        help="rerun only the last run's survivors of each module, with the tests as they are now",
    )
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
        score = run_module(name, survivors=args.survivors)
        print(score.line(), flush=True)
        for mutant in score.survived:
            print(f"    survived  {mutant}")
        ok &= score.ratio >= TARGET
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
