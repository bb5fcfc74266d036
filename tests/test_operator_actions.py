"""The operator-action table: each action once, who may perform it, and the console's words read through it."""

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
