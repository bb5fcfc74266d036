"""The PackTags register map of the Modbus TCP server: one table, which the server serves and
``cell packtags map`` prints.

All tags are holding registers (function 3 reads, 6/16 write). ``address`` is the 0-based PDU address; the
1-based reference PLCs and ``mbpoll -r`` use is ``address + 1``. 32-bit counters take two registers, high word
first. Speeds are parts/min x 10. Only the command registers (``access = "rw"``) may be written, and only when
the config enables writes for the client's address.

Command handshake (PackTags ``CntrlCmd`` / ``CmdChangeRequest``): write the PackML command number to
``CntrlCmd`` and 1 to ``CmdChangeRequest`` (both in one write-multiple, or one after the other). The cell takes
the request, queues the command on the runner (the same state table and interlocks as every source), writes
``CmdResult``, increments ``CmdAck`` and sets ``CmdChangeRequest`` back to 0: wait for that, then read
``CmdResult``. The status registers are written as the command left them before that handshake, so a read
after it sees the command's effect (its state, an order's refusal warning). ``UnitMode`` / ``UnitModeChangeRequest`` work alike.

Production orders (a served cell, ``cell.packtags.plc_orders``): write ``OrderProductID``, ``OrderLotNumber`` and
``OrderQuantity``, then command Start as above. A Start with order registers that are not all 0 queues that
order through the cell's order desk (``CmdResult`` 1) or refuses it (``CmdResult`` 4); either way the cell
writes ``OrderResult`` and ``OrderID`` and sets the order registers back to 0 before it acknowledges. A Start
with the order registers at 0 is the plain Start.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

from cell.core.packml import Command, State, UnitMode


@dataclass(frozen=True)
class Register:
    name: str  # the PackTags name
    address: int  # 0-based PDU address
    words: int  # 1 (uint16) or 2 (uint32, high word first)
    access: str  # "r" or "rw"
    scale: int  # raw = value x scale
    meaning: str


SPEED_SCALE = 10

#: Results in ``CmdResult``.
CMD_RESULTS: Mapping[int, str] = {
    0: "no command yet",
    1: "performed",
    2: "refused by the state table, the unit mode or an open interlock",
    3: "not a PackML command / unit mode number",
    4: "Start made an order of the order registers, and it was refused: OrderResult says why",
}

#: Results in ``OrderResult``: what a Start made of the order registers (cell.packtags.plc_orders).
ORDER_RESULTS: Mapping[int, str] = {
    0: "no order yet",
    1: "queued (OrderID)",
    2: "refused: the lot (OrderLotNumber)",
    3: "refused: the product (OrderProductID: not a product of this cell, or its recipe not qualified)",
    4: "refused: the quantity (OrderQuantity)",
    5: "refused: the cell could not record it (the warning PLC_ORDER_REFUSED says why)",
}
#: The OrderResult of a refusal, by the order field it names (cell.orders.OrderRefused.field).
ORDER_REFUSED_BY_FIELD: Mapping[str, int] = {"lot_id": 2, "recipe": 3, "quantity": 4, "order": 5}

REGISTERS: tuple[Register, ...] = (
    Register(
        "StateCurrent",
        0,
        1,
        "r",
        1,
        "PackML state number (" + ", ".join(f"{s.value} {s.label}" for s in State) + ")",
    ),
    Register("UnitModeCurrent", 1, 1, "r", 1, ", ".join(f"{m.value} {m.label}" for m in UnitMode)),
    Register("CurMachSpeed", 2, 1, "r", SPEED_SCALE, "parts/min of Execute time x 10"),
    Register(
        "MachSpeed", 3, 1, "r", SPEED_SCALE, "speed setpoint, parts/min x 10 (0: as fast as the cell goes)"
    ),
    Register(
        "EquipmentInterlock",
        4,
        1,
        "r",
        1,
        "bit 0 Blocked (pallet, bin, a question), bit 1 Starved (no washers)",
    ),
    Register(
        "StopReason", 5, 1, "r", 1, "number of the alarm that stopped, held or suspended the unit (0: none)"
    ),
    Register("AlarmCount", 6, 1, "r", 1, "active faults (Admin.Alarm[])"),
    Register("WarningCount", 7, 1, "r", 1, "active warnings (Admin.Warning[])"),
    Register(
        "FirstAlarm",
        8,
        1,
        "r",
        1,
        "number of the first active alarm or warning (cell packtags map, alarm table)",
    ),
    Register(
        "Heartbeat", 9, 1, "r", 1, "counts up (mod 65536) on every update: a PLC watchdog sees a live cell"
    ),
    Register("ProdProcessedCount", 10, 2, "r", 1, "parts that reached the pallet or the reject bin"),
    Register("ProdDefectiveCount", 12, 2, "r", 1, "parts to the reject bin"),
    Register("ProdConsumedCount", 14, 2, "r", 1, "washers taken from the feeder"),
    Register("StateCurrentTime", 16, 2, "r", 1, "s in the current state"),
    Register("ModeCurrentTime", 18, 2, "r", 1, "s in the current unit mode"),
    Register("ProdLostCount", 20, 2, "r", 1, "parts lost (with an alarm)"),
    Register("TargetParts", 22, 2, "r", 1, "parts the lot is to make"),
    Register(
        "CntrlCmd",
        100,
        1,
        "rw",
        1,
        "PackML command (" + ", ".join(f"{c.value} {c.label}" for c in Command) + ")",
    ),
    Register("CmdChangeRequest", 101, 1, "rw", 1, "write 1: perform CntrlCmd; the cell sets 0 when taken"),
    Register("UnitMode", 102, 1, "rw", 1, "requested unit mode"),
    Register(
        "UnitModeChangeRequest", 103, 1, "rw", 1, "write 1: change to UnitMode; the cell sets 0 when taken"
    ),
    Register("MachSpeedCmd", 104, 1, "rw", SPEED_SCALE, "speed setpoint, parts/min x 10"),
    Register("CmdAck", 110, 1, "r", 1, "counts up (mod 65536) each time a change request is taken"),
    Register("CmdResult", 111, 1, "r", 1, "; ".join(f"{k} {v}" for k, v in CMD_RESULTS.items())),
    Register("OrderProductID", 120, 2, "rw", 1, "the order's product number (plc_orders.products)"),
    Register("OrderLotNumber", 122, 2, "rw", 1, "the order's lot number (the lot id is its digits)"),
    Register("OrderQuantity", 124, 2, "rw", 1, "the order's parts"),
    Register("OrderResult", 130, 1, "r", 1, "; ".join(f"{k} {v}" for k, v in ORDER_RESULTS.items())),
    Register("OrderID", 131, 2, "r", 1, "the order the last Start queued (0: none)"),
)
BY_NAME: Mapping[str, Register] = {r.name: r for r in REGISTERS}
SIZE = max(r.address + r.words for r in REGISTERS)
WRITABLE: frozenset[int] = frozenset(
    a for r in REGISTERS if r.access == "rw" for a in range(r.address, r.address + r.words)
)


def encode(reg: Register, value: float) -> list[int]:
    """Register words of ``value`` (scaled, clamped to the register's range, high word first)."""
    raw = max(0, min(int(round(value * reg.scale)), (1 << (16 * reg.words)) - 1))
    return [(raw >> 16) & 0xFFFF, raw & 0xFFFF] if reg.words == 2 else [raw]


def decode(reg: Register, words: list[int]) -> float:
    raw = (words[0] << 16 | words[1]) if reg.words == 2 else words[0]
    return raw / reg.scale if reg.scale != 1 else raw


def format_map() -> str:
    """The register map as text (``cell packtags map``)."""
    head = ("ref", "address", "type", "access", "tag", "meaning")
    rows = [head] + [
        (
            str(r.address + 1),
            str(r.address),
            "uint32" if r.words == 2 else "uint16",
            r.access,
            r.name,
            r.meaning,
        )
        for r in REGISTERS
    ]
    w = [max(len(row[i]) for row in rows) for i in range(5)]
    return "\n".join(
        "  ".join(cell.ljust(w[i]) for i, cell in enumerate(row[:5])) + "  " + row[5] for row in rows
    ).rstrip()
