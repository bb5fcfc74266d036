"""What the operator can tell the cell: one table, each action once, with who may perform it, in which states,
what it carries and what it changes; the console, the HMI, its hub, the simulated operator and ``cell lot``
all go through it.

Who (the channel, the part of a ``source`` before ``:``): ``console`` the terminal of ``cell run``, ``hmi`` a
user of the web HMI with the operator role (a viewer is refused before the table is asked), ``sim-operator``
the simulated person of a simulated cell, ``cli`` ``cell lot <verb>`` with no controller holding the cell (a
running controller refuses it: the action is then taken at its console or HMI). A running cell takes an action
at its next safe point in every PackML state; what the action itself refuses (a pallet exchange while a slot is
unconfirmed, an answer to a question that is not open) is refused by the workflow core.

``python -m cell.core.operator_actions`` prints the table.
"""

from __future__ import annotations

from dataclasses import dataclass

from cell.core.packml import State

#: Every channel a running cell takes actions from.
LIVE = frozenset({"console", "hmi", "sim-operator"})
#: Every PackML state: the runner performs the action at its next safe point, whatever the unit is doing.
EVERY_STATE = frozenset(State)


@dataclass(frozen=True)
class OperatorAction:
    name: str  # what the HMI's form, the hub and the runner's queue call it
    word: str | None  # the console's words for it (None: not at the console)
    carries: tuple[str, ...]  # its arguments, in order
    who: frozenset[str]  # the channels that may perform it
    states: frozenset[State]  # the states a running cell takes it in
    changes: str  # what it changes in the cell's memory and the trace
    record: str | None = None  # the trace's ``operator_actions`` row it writes (None: a table of its own)
    offline: str | None = None  # the ``cell lot`` verb that performs it without a controller, and its help

    def check(self, source: str, args: tuple, state: State | None = None) -> None:
        """Refuse (ValueError) an action from a channel not allowed it, with the wrong number of arguments, or
        in a state it is not taken in."""
        channel = source.split(":", 1)[0]
        if channel not in self.who:
            raise ValueError(f"{self.name}: not taken from {channel} (only {', '.join(sorted(self.who))})")
        if len(args) != len(self.carries):
            raise ValueError(f"{self.name}: carries {', '.join(self.carries) or 'nothing'}, got {len(args)}")
        if state is not None and state not in self.states:
            raise ValueError(f"{self.name}: not taken in {state.label}")


TABLE: tuple[OperatorAction, ...] = (
    OperatorAction(
        "pallet",
        "pallet",
        (),
        LIVE | {"cli"},
        EVERY_STATE,
        "a new, empty pallet is loaded in the trace and the pallet map starts anew (refused while a slot of the "
        "full one is unconfirmed)",
        record="pallet_exchanged",
        offline="an empty pallet was put in place (the full one taken away)",
    ),
    OperatorAction(
        "bin",
        "bin",
        (),
        LIVE | {"cli"},
        EVERY_STATE,
        "the reject bin's count is zero",
        offline="the reject bin was emptied",
    ),
    OperatorAction(
        "hopper",
        "hopper",
        (),
        LIVE | {"cli"},
        EVERY_STATE,
        "the hopper counts as refilled: the feeder is probed again",
        record="hopper_refilled",
        offline="the hopper was refilled",
    ),
    OperatorAction(
        "slot",
        "slot occupied|empty",
        ("occupied",),
        frozenset({"console"}),
        EVERY_STATE,
        "the first open question about a slot is answered (it is the answer below for that slot's part)",
    ),
    OperatorAction(
        "answer",
        "part ID there|gone",
        ("part_id", "there"),
        LIVE | {"cli"},
        EVERY_STATE,
        "the open question about a washer in its slot or the bin is settled; gone: traced lost (PART_LOST)",
    ),
    OperatorAction(
        "ack",
        None,
        ("alarm_id",),
        frozenset({"hmi"}),
        EVERY_STATE,
        "the alarm is acknowledged (who and when is recorded)",
        record="alarm_acknowledged",
    ),
)
BY_NAME = {a.name: a for a in TABLE}


def lookup(name: str) -> OperatorAction:
    """The action called ``name``; ValueError for one that is not in the table."""
    try:
        return BY_NAME[name]
    except KeyError:
        raise ValueError(f"unknown operator action {name!r}") from None


def parse_console(line: str) -> tuple[OperatorAction, tuple] | None:
    """The action a console line asks for and its arguments; None when the line is not one (a PackML command,
    ``quit``, or an action's words misspelt: then the console's help is the answer)."""
    words = line.strip().lower().split()
    if not words:
        return None
    if words[0] in ("pallet", "bin", "hopper"):  # "pallet exchanged" is "pallet"
        return BY_NAME[words[0]], ()
    if words[0] == "slot" and len(words) == 2 and words[1] in ("occupied", "empty"):
        return BY_NAME["slot"], (words[1] == "occupied",)
    if words[0] == "part" and len(words) == 3 and words[2] in ("there", "gone"):
        return BY_NAME["answer"], (line.split()[1], words[2] == "there")  # the part id as typed
    return None


def format_table() -> str:
    """The table as text, one action a line."""
    rows = [f"{'action':<8} {'console':<20} {'carries':<16} {'who':<34} changes"]
    for a in TABLE:
        who = ", ".join(sorted(a.who))
        rows.append(
            f"{a.name:<8} {a.word or '-':<20} {', '.join(a.carries) or '-':<16} {who:<34} {a.changes}"
        )
    return "\n".join(rows)


if __name__ == "__main__":
    print(format_table())
