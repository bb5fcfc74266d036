"""The operator-action table: each action once, who may perform it, and the console's words read through it."""

import concurrent.futures

import pytest

from cell.core import operator_actions as oa
from cell.core.packml import State


def test_each_action_is_in_the_table_once_and_prints():
    names = [a.name for a in oa.TABLE]
    assert sorted(names) == ["ack", "answer", "bin", "hopper", "pallet", "slot"]
    text = oa.format_table()
    assert all(f"\n{n} " in text for n in names)
    assert oa.lookup("pallet").record == "pallet_exchanged"


@pytest.mark.parametrize(
    ("line", "expected"),
    [
        ("pallet", ("pallet", ())),
        ("Pallet exchanged", ("pallet", ())),
        ("bin", ("bin", ())),
        ("hopper", ("hopper", ())),
        ("slot occupied", ("slot", (True,))),
        ("slot empty", ("slot", (False,))),
        ("part W-0007 gone", ("answer", ("W-0007", False))),
        ("part W-0007 THERE", ("answer", ("W-0007", True))),
        ("slot maybe", None),
        ("part W-0007", None),
        ("hold", None),
        ("   ", None),
    ],
)
def test_console_words(line, expected):
    parsed = oa.parse_console(line)
    assert (parsed and (parsed[0].name, parsed[1])) == expected


def test_who_and_what_an_action_carries_are_checked():
    oa.lookup("ack").check("hmi:ann", (3,), State.EXECUTE)
    with pytest.raises(ValueError, match="ack: not taken from console"):
        oa.lookup("ack").check("console", (3,))
    with pytest.raises(ValueError, match="slot: not taken from hmi"):
        oa.lookup("slot").check("hmi:ann", (True,))
    with pytest.raises(ValueError, match="answer: carries part_id, there, got 1"):
        oa.lookup("answer").check("cli", ("W-1",))
    with pytest.raises(ValueError, match="unknown operator action 'jump'"):
        oa.lookup("jump")
    offline = {a.name for a in oa.TABLE if "cli" in a.who}
    assert offline == {"pallet", "bin", "hopper", "answer"}


class _Runner:
    """What the console performs its words on, recorded (the words' checks are the table's, tested above)."""

    def __init__(self) -> None:
        self.calls: list[tuple] = []
        self.actions = self  # the operator's desk the console hands an action to

    def action(self, name, *args, source):
        self.calls.append(("action", name, args, source))

    def send(self, cmd):
        self.calls.append(("command", cmd))
        done: concurrent.futures.Future = concurrent.futures.Future()
        done.set_result(None)
        return done

    def shutdown(self):
        self.calls.append(("quit",))


def test_a_console_line_becomes_an_action_a_command_or_quit_and_a_bad_word_is_answered():
    from cell.core.packml import Command
    from cell.ports.console import CONSOLE_HELP, console_word

    runner = _Runner()
    assert console_word(runner, "Pallet exchanged") is None
    assert console_word(runner, "part W-0007 gone") is None
    assert console_word(runner, "reset") is None
    assert console_word(runner, "   ") is None
    assert console_word(runner, "quit") is None
    assert runner.calls == [
        ("action", "pallet", (), "console"),
        ("action", "answer", ("W-0007", False), "console"),
        ("command", Command.RESET),
        ("quit",),
    ]
    reply = console_word(runner, "jump")
    assert reply is not None and reply.endswith(CONSOLE_HELP) and "jump" in reply
    assert runner.calls[-1] == ("quit",), "a word the console does not know performs nothing"


def test_cell_lot_performs_its_actions_through_the_runners_dispatch_and_trace_port(
    tmp_path, capsys, monkeypatch
):
    """`cell lot pallet|hopper` write the rows a running cell's desk writes, through the writer the runner
    writes through: its intent mark beside the DB follows the exchange, as after a running cell's."""
    from cell.cli import main
    from cell.runner import operator
    from cell.trace import TraceDB
    from cell.trace.mark import mark_path, read_mark

    db = tmp_path / "c.db"
    with TraceDB(db, cell_id="sim") as trace:
        trace.load_pallet(2, 3)
    performed = []
    real = operator.perform  # the one dispatch, watched

    def spy(name, args, **kw):
        performed.append((name, args, kw["source"], type(kw["trace"]).__name__))
        return real(name, args, **kw)

    monkeypatch.setattr(operator, "perform", spy)
    assert main(["lot", "pallet", "--db", str(db)]) == 0
    assert main(["lot", "hopper", "--db", str(db)]) == 0
    assert capsys.readouterr().out == "pallet 1 removed, pallet 2 in place\nhopper refilled\n"
    assert performed == [("pallet", (), "cli", "TraceWriter"), ("hopper", (), "cli", "TraceWriter")]
    mark = read_mark(mark_path(db))
    assert (mark.pallet_id, mark.rows, mark.cols) == (2, 2, 3)
    with TraceDB(db, readonly=True) as trace:
        rows = [(a["action"], a["detail"], a["source"]) for a in trace.operator_actions()]
    assert rows == [
        ("pallet_exchanged", {"removed": 1, "loaded": 2}, "cli"),
        ("hopper_refilled", None, "cli"),
    ]
