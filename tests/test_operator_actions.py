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

    def operator_action(self, name, *args, source):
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
