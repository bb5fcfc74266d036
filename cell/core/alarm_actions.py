"""What each alarm asks of the operator: one table, read by the terminal's progress line, the web HMI and the
PackTags servers (``Alarm[].ID`` and ``StopReason`` are the numbers here).

An alarm's *message* says what happened (it is raised with it and traced); the *action* here says what the
operator does about it. Each alarm has one row with two wordings of the same action: ``hmi`` in the words of
the HMI's buttons (the screens, the PLC's alarm message) and ``console`` in the words typed at the terminal of
``cell run`` (``pallet``, ``bin`` ...), so neither screen shows the other's words. A row without a console
wording has no word to type and reads the same on both. ``{pallet}`` in an action is the pallet in place.
Interlock alarms (``DOOR_OPEN``, ``ESTOP`` ...) take their action from the interlock table
(``cell.core.interlocks``, the cell config's ``interlocks`` rows and their ``remedy``), which may rename or add
them; their rows here give only the number and the category.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from cell.core.interlocks import DEFAULT_TABLE as INTERLOCKS


@dataclass(frozen=True)
class AlarmAction:
    code: str
    number: int  # PackTags Alarm[].ID / StopReason
    category: str  # "warning" (the cell waits) or "fault" (the cell aborted)
    hmi: str  # what the operator does, in the words of the HMI's buttons
    console: str | None = None  # the same in the words typed at the terminal (None: as ``hmi``)

    @property
    def console_text(self) -> str:
        return self.console if self.console is not None else self.hmi


def _interlock(code: str, number: int, category: str) -> AlarmAction:
    """An interlock alarm's row: its action is the default interlock table's remedy."""
    return AlarmAction(code, number, category, next(r.remedy for r in INTERLOCKS if r.alarm == code))


_RESTART = ("then press Clear, Reset and Start", "then type `clear`, `reset`, `start`")

#: Numbers: 1xx blocked or starved (Suspended), 2xx the cell held itself, 3xx device faults, 4xx interlocks,
#: 5xx part bookkeeping, 6xx plant links, 9xx anything else.
TABLE: tuple[AlarmAction, ...] = (
    AlarmAction(
        "PALLET_FULL",
        101,
        "warning",
        "put an empty pallet in place of pallet {pallet}, then press Pallet exchanged (Pallet page)",
        "exchange pallet {pallet}, then type `pallet`",
    ),
    AlarmAction(
        "REJECT_BIN_FULL",
        102,
        "warning",
        "empty the reject bin, then press Bin emptied (Pallet page)",
        "empty the reject bin, then type `bin`",
    ),
    AlarmAction(
        "HOPPER_EMPTY",
        103,
        "warning",
        "refill the hopper, then press Hopper refilled (Pallet page)",
        "refill the hopper, then type `hopper`",
    ),
    AlarmAction(
        "PLACE_UNCONFIRMED",
        104,
        "warning",
        "look at the pallet slot named, then answer Slot occupied or Slot empty (Pallet page)",
        "look at the pallet slot, then type `slot occupied` or `slot empty`",
    ),
    AlarmAction(
        "REJECT_UNCONFIRMED",
        105,
        "warning",
        "look in the reject bin for the part named, then answer Part is there or Part is gone (Pallet page)",
        "look in the reject bin, then type `part ID there` or `part ID gone`",
    ),
    AlarmAction(
        "FLIP_BUDGET",
        201,
        "warning",
        "check the feeder surface and the lighting, then press Unhold",
        "check the feeder surface and the lighting, then type `unhold`",
    ),
    AlarmAction(
        "PICK_BUDGET",
        202,
        "warning",
        "check the gripper and the pick height, then press Unhold",
        "check the gripper and the pick height, then type `unhold`",
    ),
    AlarmAction(
        "TRACE_WRITE_FAILED",
        203,
        "fault",
        "free space on (or repair) the trace's storage named in the message, then press Unhold",
        "free space on (or repair) the trace's storage named in the message, then type `unhold`",
    ),
    AlarmAction(
        "DEVICE_TIMEOUT",
        301,
        "fault",
        f"check the device named in the message, {_RESTART[0]}",
        f"check the device named in the message, {_RESTART[1]}",
    ),
    AlarmAction(
        "DEVICE_FAULT",
        302,
        "fault",
        f"fix the device fault named in the message, {_RESTART[0]}",
        f"fix the device fault named in the message, {_RESTART[1]}",
    ),
    AlarmAction(
        "DEVICE_DISCONNECTED",
        303,
        "fault",
        f"reconnect the device named in the message, {_RESTART[0]}",
        f"reconnect the device named in the message, {_RESTART[1]}",
    ),
    AlarmAction(
        "DEVICE_PROTOCOL",
        304,
        "fault",
        f"check the device's program and version, {_RESTART[0]}",
        f"check the device's program and version, {_RESTART[1]}",
    ),
    AlarmAction(
        "DEVICE_PART_STUCK",
        305,
        "fault",
        f"remove the washer from the gripper, {_RESTART[0]}",
        f"remove the washer from the gripper, {_RESTART[1]}",
    ),
    AlarmAction(
        "DEVICE_PART_MISSING",
        306,
        "fault",
        "look for the washer (gripper, floor); Clear asks the part-present sensor and records what it finds",
        "look for the washer (gripper, floor); `clear` asks the part-present sensor and records what it finds",
    ),
    _interlock("ESTOP", 401, "fault"),
    _interlock("ROBOT_POWER_OFF", 402, "fault"),
    _interlock("DOOR_OPEN", 403, "warning"),
    AlarmAction(
        "PART_LOST", 501, "fault", "look for the washer named in the message; it is recorded as lost"
    ),
    AlarmAction("PART_FOUND", 502, "warning", "none: the washer found in the gripper continues"),
    AlarmAction("INSPECTION_FAILED", 503, "warning", "none: the part is rejected as not inspectable"),
    AlarmAction(
        "TRACE_LOST",
        505,
        "fault",
        "the trace lost commits: check the pallet and the reject bin, then confirm them at the cell's "
        "computer (cell lot recover)",
        "the trace lost commits: check the pallet and the reject bin, then `cell lot recover` "
        "(--pallet-exchanged or --occupied R,C ..., and --bin N)",
    ),
    AlarmAction("LOT_CLOSED_AT_RESTART", 504, "warning", "none: the interrupted lot was closed as aborted"),
    AlarmAction(
        "MQTT_BEHIND",
        601,
        "warning",
        "none: the cell runs on and keeps its telemetry; check the plant's MQTT broker and the network",
    ),
    AlarmAction(
        "PLC_ORDER_REFUSED",
        602,
        "warning",
        "none: the line PLC's order was not queued (the message names the field and why); the PLC sends a "
        "corrected one, which clears this",
    ),
)
BY_CODE: Mapping[str, AlarmAction] = {a.code: a for a in TABLE}
OTHER_DEVICE = AlarmAction(
    "DEVICE_*",
    399,
    "fault",
    f"see the message, fix the device, {_RESTART[0]}",
    f"see the message, fix the device, {_RESTART[1]}",
)
UNKNOWN = AlarmAction("*", 999, "warning", "see the message")


def device_alarm_code(kind: str, code: str | None) -> str:
    """The alarm code of a device failure (``adapters.errors.DeviceError`` ``kind`` and device ``code``):
    ``DEVICE_<KIND>``, or ``DEVICE_<CODE>`` for the cell's own checks raised as plain device errors
    (``PART_STUCK``, ``PART_MISSING``). The message, not the code, carries the device and its own code."""
    return f"DEVICE_{kind.upper() if kind != 'device_error' else (code or 'ERROR')}"


def lookup(code: str, remedies: Mapping[str, str] | None = None) -> AlarmAction:
    """The action for ``code``; ``remedies`` (alarm code -> remedy, from the interlock table) override the
    table's action for interlock alarms (a remedy reads the same on the HMI and at the terminal)."""
    base = BY_CODE.get(code) or (OTHER_DEVICE if code.startswith("DEVICE_") else UNKNOWN)
    if remedies and code in remedies:
        return AlarmAction(code, base.number, base.category, remedies[code])
    return (
        base if base.code == code else AlarmAction(code, base.number, base.category, base.hmi, base.console)
    )


def action_text(
    code: str, *, pallet: int | None = None, remedies: Mapping[str, str] | None = None, console: bool = False
) -> str:
    """What the operator does about ``code`` now (``{pallet}`` filled in), in the HMI's words or, with
    ``console``, in the terminal's."""
    act = lookup(code, remedies)
    text = act.console_text if console else act.hmi
    return text.replace("{pallet}", "" if pallet is None else str(pallet))


def format_table(*, console: bool = False) -> str:
    """The table as text (``cell packtags map`` prints it with the register map), in the HMI's words or, with
    ``console``, in the terminal's."""
    rows = [("id", "alarm", "category", "operator action")]
    rows += [
        (str(a.number), a.code, a.category, (a.console_text if console else a.hmi).replace("{pallet}", "N"))
        for a in (*TABLE, OTHER_DEVICE, UNKNOWN)
    ]
    w = [max(len(r[i]) for r in rows) for i in range(3)]
    return "\n".join(f"{r[0]:>{w[0]}}  {r[1]:<{w[1]}}  {r[2]:<{w[2]}}  {r[3]}".rstrip() for r in rows)
