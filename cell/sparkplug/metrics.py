"""The one table of the cell's Sparkplug B metrics: name, Sparkplug datatype, unit, alias and where each value
comes from (the PackTags snapshot, a PackML state change, or a finished part).

Datatype numbers and the value field each uses are Eclipse Sparkplug 3.0, chapter 6 ("Payloads", datatypes)
and ``sparkplug_b.proto`` (Eclipse Tahu): Int8/16/32 and UInt8/16 in ``int_value``, Int64/UInt64/DateTime in
``long_value``, Float, Double, Boolean and String in their own fields. The README's metric list is printed from
this table (``cell packtags sparkplug``).
"""

from __future__ import annotations

import enum
import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from cell.ports.snapshot import PackTags
    from cell.runner import FinishedPart


class DataType(enum.IntEnum):
    """Sparkplug B ``DataType`` numbers (sparkplug_b.proto) of the types the cell publishes."""

    INT32 = 3
    INT64 = 4
    UINT64 = 8
    FLOAT = 9
    DOUBLE = 10
    BOOLEAN = 11
    STRING = 12
    DATETIME = 13

    @property
    def label(self) -> str:
        return {"INT32": "Int32", "INT64": "Int64", "UINT64": "UInt64", "DATETIME": "DateTime"}.get(
            self.name, self.name.capitalize()
        )


#: which proto field carries a value of each type (Sparkplug 3.0, chapter 6)
VALUE_FIELD: dict[DataType, str] = {
    DataType.INT32: "int_value",
    DataType.INT64: "long_value",
    DataType.UINT64: "long_value",
    DataType.DATETIME: "long_value",
    DataType.FLOAT: "float_value",
    DataType.DOUBLE: "double_value",
    DataType.BOOLEAN: "boolean_value",
    DataType.STRING: "string_value",
}


@dataclass(frozen=True)
class Metric:
    name: str
    datatype: DataType
    unit: str
    source: str  # "node" | "snapshot" | "state" | "part": what publishes it
    description: str
    read: Callable | None = (
        None  # PackTags (snapshot) / (State, UnitMode) (state) / FinishedPart (part) -> value
    )


def _alarms(t: PackTags, category: str) -> str:
    rows = [
        {"id": a.number, "alarm_id": a.alarm_id, "code": a.code, "message": a.message}
        for a in t.alarms
        if (a.category == "fault") == (category == "fault")
    ]
    return json.dumps(rows, separators=(",", ":"))


def _teeth(p: FinishedPart) -> str:
    return json.dumps(list(p.teeth), separators=(",", ":"))


# fmt: off
NODE_METRICS: tuple[Metric, ...] = (
    Metric("bdSeq", DataType.UINT64, "", "node", "birth/death sequence of this MQTT session (also in NDEATH)"),
    Metric("Node Control/Rebirth", DataType.BOOLEAN, "", "node", "write true (NCMD) to have the cell rebirth"),
    Metric("Properties/Cell", DataType.STRING, "", "node", "the cell config's name"),
)

S, B, I32, I64, F = DataType.STRING, DataType.BOOLEAN, DataType.INT32, DataType.INT64, DataType.FLOAT
DEVICE_METRICS: tuple[Metric, ...] = (
    Metric("Status/StateCurrent", I32, "", "state", "PackML state number (0-17)", lambda s: int(s)),
    Metric("Status/StateCurrentName", S, "", "state", "PackML state name", lambda s: s.label),
    Metric("Status/UnitModeCurrent", I32, "", "snapshot", "unit mode (1 Production, 2 Maintenance, 3 Manual)",
           lambda t: int(t.unit_mode)),
    Metric("Status/UnitModeCurrentName", S, "", "snapshot", "unit mode name", lambda t: t.unit_mode.label),
    Metric("Status/Step", S, "", "snapshot", "Execute step (feed, pick ...); empty outside Execute",
           lambda t: t.step or ""),
    Metric("Status/MachSpeed", F, "parts/min", "snapshot", "speed setpoint (0: as fast as it goes)",
           lambda t: t.mach_speed_ppm),
    Metric("Status/CurMachSpeed", F, "parts/min", "snapshot", "parts per minute of Execute time",
           lambda t: round(t.cur_mach_speed_ppm, 3)),
    Metric("Status/EquipmentBlocked", B, "", "snapshot", "the pallet, the bin or a question holds it up",
           lambda t: t.blocked),
    Metric("Status/EquipmentStarved", B, "", "snapshot", "no washers", lambda t: t.starved),
    Metric("Admin/ProdProcessedCount", I64, "parts", "snapshot", "parts that reached the pallet or the bin",
           lambda t: t.processed),
    Metric("Admin/ProdDefectiveCount", I64, "parts", "snapshot", "parts to the reject bin", lambda t: t.defective),
    Metric("Admin/ProdConsumedCount", I64, "parts", "snapshot", "washers taken from the feeder",
           lambda t: t.consumed),
    Metric("Admin/ProdGoodCount", I64, "parts", "snapshot", "parts placed on a pallet", lambda t: t.good),
    Metric("Admin/ProdLostCount", I64, "parts", "snapshot", "washers lost on the way", lambda t: t.lost),
    Metric("Admin/StopReason", I32, "", "snapshot", "alarm number that stopped, held or suspended it (0: none)",
           lambda t: t.stop_reason),
    Metric("Admin/AlarmCount", I32, "", "snapshot", "active faults", lambda t: len(t.faults)),
    Metric("Admin/WarningCount", I32, "", "snapshot", "active warnings", lambda t: len(t.warnings)),
    Metric("Admin/Alarms", S, "JSON", "snapshot", "active faults: [{id, alarm_id, code, message}]",
           lambda t: _alarms(t, "fault")),
    Metric("Admin/Warnings", S, "JSON", "snapshot", "active warnings: [{id, alarm_id, code, message}]",
           lambda t: _alarms(t, "warning")),
    Metric("Lot/ID", S, "", "snapshot", "the lot running", lambda t: t.lot_id),
    Metric("Lot/Recipe", S, "", "snapshot", "its recipe", lambda t: t.recipe),
    Metric("Lot/TargetParts", I64, "parts", "snapshot", "parts the lot asks for", lambda t: t.target_parts),
    Metric("Part/ID", S, "", "part", "the part finished (one DDATA per part, stamped t_done)", lambda p: p.part_id),
    Metric("Part/Verdict", S, "", "part", "good | reject", lambda p: p.verdict),
    Metric("Part/Defects", S, "", "part", "defect kinds, comma-separated", lambda p: ",".join(p.defects)),
    Metric("Part/Destination", S, "", "part", "pallet P slot r,c | reject bin", lambda p: p.destination),
    Metric("Part/ToothCount", I32, "teeth", "part", "teeth counted in the close-up (-1: not inspectable)",
           lambda p: -1 if p.tooth_count is None else p.tooth_count),
    Metric("Part/Teeth", S, "JSON", "part",
           "per-tooth measurements: [{start_deg, stop_deg, width_deg, length_px, width_mm, length_mm ...}]", _teeth),
)

#: what a host may write (DCMD), born in the DBIRTH only when mqtt.commands_enabled: a PackML command or a
#: unit-mode request, performed through the runner's queue
COMMAND_METRICS: tuple[Metric, ...] = (
    Metric("Command/CntrlCmd", DataType.INT32, "", "dcmd", "PackML command number (1 Reset ... 10 Complete)"),
    Metric("Command/UnitMode", DataType.INT32, "", "dcmd", "unit mode to change to (1, 2, 3)"),
)
# fmt: on

#: aliases: node metrics 1.., device metrics 101.., commands 201.. (unique within the edge node, Sparkplug 3.0
#: chapter 6, aliases: births carry name and alias, data and commands the alias only)
ALIASES: dict[str, int] = (
    {m.name: 1 + i for i, m in enumerate(NODE_METRICS)}
    | {m.name: 101 + i for i, m in enumerate(DEVICE_METRICS)}
    | {m.name: 201 + i for i, m in enumerate(COMMAND_METRICS)}
)
BY_NAME: dict[str, Metric] = {m.name: m for m in (*NODE_METRICS, *DEVICE_METRICS, *COMMAND_METRICS)}
BY_ALIAS: dict[int, Metric] = {ALIASES[name]: m for name, m in BY_NAME.items()}
SNAPSHOT_METRICS = tuple(m for m in DEVICE_METRICS if m.source == "snapshot")
STATE_METRICS = tuple(m for m in DEVICE_METRICS if m.source == "state")
PART_METRICS = tuple(m for m in DEVICE_METRICS if m.source == "part")


def snapshot_values(t: PackTags) -> dict[str, object]:
    return {m.name: m.read(t) for m in SNAPSHOT_METRICS}


def state_values(state) -> dict[str, object]:
    return {m.name: m.read(state) for m in STATE_METRICS}


def part_values(p: FinishedPart) -> dict[str, object]:
    return {m.name: m.read(p) for m in PART_METRICS}


def initial_part_values() -> dict[str, object]:
    """The Part/* metrics' values in a birth before any part has finished (every metric is born with a value)."""
    return {
        m.name: (-1 if m.datatype in (DataType.INT32, DataType.INT64) else "[]" if m.unit == "JSON" else "")
        for m in PART_METRICS
    }


def format_table() -> str:
    """The metric list as a Markdown table (the README prints it; ``cell packtags sparkplug``)."""
    rows = [
        "| metric | message | datatype | alias | unit | published | meaning |",
        "|---|---|---|---|---|---|---|",
    ]
    when = {
        "node": "birth",
        "snapshot": "birth, on change",
        "state": "birth, every state change",
        "part": "birth, every finished part",
        "dcmd": "written by a host",
    }
    for m in NODE_METRICS:
        rows.append(
            f"| `{m.name}` | NBIRTH | {m.datatype.label} | {ALIASES[m.name]} | {m.unit} | "
            f"{when[m.source]} | {m.description} |"
        )
    for m in DEVICE_METRICS:
        rows.append(
            f"| `{m.name}` | DBIRTH, DDATA | {m.datatype.label} | {ALIASES[m.name]} | {m.unit} | "
            f"{when[m.source]} | {m.description} |"
        )
    for m in COMMAND_METRICS:
        rows.append(
            f"| `{m.name}` | DBIRTH, DCMD | {m.datatype.label} | {ALIASES[m.name]} | | "
            f"{when[m.source]} | {m.description} |"
        )
    return "\n".join(rows)
