"""The PackTags of the running cell (OPC 30050 / ISA-TR88.00.02 Status and Admin tags, and what the operator's
screens show beside them), as one frozen snapshot taken from the runner.

:func:`snapshot` reads only the runner's memory (PackML machine, core counts, alarms, pallet map), never the
trace DB, so it is cheap enough to take on every state change. The web HMI, the OPC UA server and the Modbus
server all serve this one snapshot: a tag has one meaning whichever way it is read.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass

from cell.core import alarm_actions
from cell.core.interlocks import command_refusal
from cell.core.packml import MODE_CHANGE_STATES, Command, State, UnitMode
from cell.report.production import OEE, oee


@dataclass(frozen=True)
class AlarmTag:
    """One active alarm (PackTags ``Admin.Alarm[]`` / ``Admin.Warning[]``)."""

    alarm_id: int  # the trace's alarm id (what an acknowledgement names)
    number: int  # PackTags Alarm[].ID (cell.core.alarm_actions)
    code: str
    category: str
    message: str
    action: str  # what the operator does about it, in the words of the HMI (cell.core.alarm_actions)
    acknowledged_by: str | None
    console_action: str  # the same in the words typed at the terminal
    raised_t_s: float | None = None  # wall time it became active (cell.ports.alarm_history)
    acked_t_s: float | None = None  # wall time it was acknowledged
    active: bool = True  # false in the history once cleared


#: PackTags ``Parameter[].ID`` of the lot's parameters (Status.Parameter[]); a PLC's order sets Lot and
#: TargetParts by these IDs (``cell.packtags.plc_orders``).
PARAMETER_IDS: dict[str, int] = {"Recipe": 1, "Lot": 2, "TargetParts": 3, "RobotSpeed": 4}


@dataclass(frozen=True)
class Parameter:
    """PackTags ``Parameter[]``: ID, Name, Unit, Value."""

    id: int
    name: str
    unit: str
    value: str


@dataclass(frozen=True)
class PackTags:
    t_wall_s: float
    state: State
    step: str | None
    unit_mode: UnitMode
    state_current_time_s: float
    mode_current_time_s: float
    mach_speed_ppm: float  # the speed setpoint (parts/min); 0 = as fast as the cell goes
    cur_mach_speed_ppm: float  # parts per minute of Execute time so far
    blocked: bool  # EquipmentInterlock.Blocked: the pallet, the bin or a question holds the cell up
    starved: bool  # EquipmentInterlock.Starved: no washers
    lot_id: str
    recipe: str
    target_parts: int
    processed: int  # ProdProcessedCount: parts that reached the pallet or the bin
    defective: int  # ProdDefectiveCount: parts to the reject bin
    consumed: int  # ProdConsumedCount: washers taken from the feeder (processed, lost, in the gripper)
    good: int
    lost: int
    alarms: tuple[AlarmTag, ...]  # every active alarm, faults and warnings
    stop_reason: int  # number of the alarm that stopped, held or suspended the unit (0: none)
    available_commands: tuple[Command, ...]  # what the state table and the interlocks accept now
    command_refusals: tuple[tuple[Command, str], ...]  # every other command and why it is refused now
    mode_change_allowed: bool
    oee: OEE
    parameters: tuple[Parameter, ...]
    pallet_id: int
    pallet_rows: int
    pallet_cols: int
    pallet_occupied: dict[tuple[int, int], str]
    pallet_uncertain: dict[tuple[int, int], str]
    reject_bin_count: int
    reject_bin_capacity: int
    in_flight: str | None
    questions: tuple[tuple[str, str, str], ...]  # (part id, "slot" | "bin", the question)
    # the OPC 30050 Admin extras: non-resetting counts (every lot in the trace DB), the time per mode and state
    acc_processed: int = 0
    acc_defective: int = 0
    acc_consumed: int = 0
    state_cumulative_s: tuple[tuple[float, ...], ...] = ()  # [unit mode][state number], index 0 unused
    acc_time_s: float = 0.0  # time the state and mode times cover (since the runner started)
    design_speed_ppm: float = 0.0  # MachDesignSpeed: 60 / the nameplate cycle time (0: not configured)
    alarm_history: tuple[AlarmTag, ...] = ()  # the last alarms, newest first

    def refusal(self, command: Command) -> str | None:
        """Why ``command`` is refused now (None: accepted)."""
        return dict(self.command_refusals).get(command)

    @property
    def faults(self) -> tuple[AlarmTag, ...]:
        return tuple(a for a in self.alarms if a.category == "fault")

    @property
    def warnings(self) -> tuple[AlarmTag, ...]:
        return tuple(a for a in self.alarms if a.category != "fault")

    def to_dict(self) -> dict:
        """JSON-ready (enums by label, slots as "row,col")."""
        d = asdict(self)
        d["state"], d["state_number"] = self.state.label, int(self.state)
        d["unit_mode"], d["unit_mode_number"] = self.unit_mode.label, int(self.unit_mode)
        d["available_commands"] = [c.label for c in self.available_commands]
        d["command_refusals"] = {c.label: why for c, why in self.command_refusals}
        for key in ("pallet_occupied", "pallet_uncertain"):
            d[key] = {f"{r},{c}": pid for (r, c), pid in getattr(self, key).items()}
        return d


def active_alarms(controller) -> list[AlarmTag]:
    """The runner's active alarms: its own (one at a time), the open interlocks' and the plant links'."""
    remedies = {row.alarm: row.remedy for row in controller.interlocks.settings.table}
    messages = dict(controller.alarms)  # the last message raised with each code
    pallet = controller.pallet.pallet_id
    ids: list[tuple[str, int]] = []
    if controller.active_alarm_id is not None:
        ids.append(controller.active_alarm_id)
    ids += [(code, alarm_id) for code, alarm_id in controller.interlocks.active_alarms.items()]
    ids += list(
        controller.link_alarms.items()
    )  # a plant link behind (MQTT_BEHIND): warnings that stop nothing
    out = []
    for code, alarm_id in ids:
        act = alarm_actions.lookup(code, remedies)
        out.append(
            AlarmTag(
                alarm_id,
                act.number,
                code,
                act.category,
                messages.get(code, code),
                alarm_actions.action_text(code, pallet=pallet, remedies=remedies),
                controller.acknowledged.get(alarm_id),
                alarm_actions.action_text(code, pallet=pallet, remedies=remedies, console=True),
            )
        )
    return out


def command_refusals(controller) -> dict[Command, str | None]:
    """Every command and why it would be refused now (None: accepted), by the decisions the runner itself takes
    at its safe point: the state and mode table first, then the interlocks (Unhold with the door open)."""
    trips = controller.interlocks.monitor.open_trips()
    return {c: controller.machine.refusal(c) or command_refusal(c, trips) for c in Command}


def snapshot(
    controller,
    *,
    mode_since_s: float | None = None,
    mach_speed_ppm: float = 0.0,
    ideal_cycle_s: float | None = None,
    history=None,
    acc_base: dict[str, int] | None = None,
) -> PackTags:
    """The PackTags of ``controller`` (a :class:`cell.runner.CellController`) now. ``mode_since_s``: the
    monotonic time the unit mode changed (default: the machine's). ``history``: an
    :class:`~cell.ports.alarm_history.AlarmHistory` that dates the alarms; ``acc_base``: the trace's
    counts of the other lots (:meth:`cell.trace.db.TraceDB.part_counts`), to which this lot's are added."""
    m, c, s = controller.machine, controller.stats, controller.settings
    now = time.monotonic()
    times = {st.label: t for st, t in m.state_times_s.items()}
    run_s = times.get("Execute", 0.0)
    alarms = active_alarms(controller)
    if history is not None:
        alarms = list(history.observe(alarms, time.time()))
    if mode_since_s is None:
        mode_since_s = m.mode_entered_at
    by_mode = m.state_times_by_mode_s
    base = acc_base or {}
    refusals = command_refusals(controller)
    waiting = m.state in (
        State.HELD,
        State.HOLDING,
        State.SUSPENDED,
        State.SUSPENDING,
        State.ABORTED,
        State.ABORTING,
        State.STOPPED,
        State.STOPPING,
    )
    core = controller.core
    bin_ = core.memory.reject_bin
    pallet = controller.pallet
    in_flight = core.in_flight.part_id if core.in_flight is not None and core.in_flight.held else None
    return PackTags(
        t_wall_s=time.time(),
        state=m.state,
        step=m.step,
        unit_mode=m.mode,
        state_current_time_s=max(0.0, now - m.state_entered_at),
        mode_current_time_s=max(0.0, now - (mode_since_s if mode_since_s is not None else now)),
        mach_speed_ppm=mach_speed_ppm,
        cur_mach_speed_ppm=c.parts_done * 60.0 / run_s if run_s > 0 else 0.0,
        blocked=m.state in (State.SUSPENDED, State.SUSPENDING) and controller.suspend_reason == "blocked",
        starved=m.state in (State.SUSPENDED, State.SUSPENDING) and controller.suspend_reason == "starved",
        lot_id=s.lot_id,
        recipe=controller.recipe_name,
        target_parts=s.target_parts,
        processed=c.parts_done,
        defective=c.reject,
        consumed=c.parts_done + c.lost + (1 if in_flight else 0),
        good=c.good,
        lost=c.lost,
        alarms=tuple(alarms),
        stop_reason=alarms[0].number if alarms and waiting else 0,
        available_commands=tuple(c for c, why in refusals.items() if why is None),
        command_refusals=tuple((c, why) for c, why in refusals.items() if why is not None),
        mode_change_allowed=m.state in MODE_CHANGE_STATES,
        oee=oee(times, c.parts_done, c.good, ideal_cycle_s),
        parameters=tuple(
            Parameter(PARAMETER_IDS[name], name, unit, value)
            for name, unit, value in (
                ("Recipe", "", controller.recipe_name),
                ("Lot", "", s.lot_id),
                ("TargetParts", "parts", str(s.target_parts)),
                ("RobotSpeed", "%", str(s.speed_pct)),
            )
        ),
        pallet_id=pallet.pallet_id,
        pallet_rows=pallet.rows,
        pallet_cols=pallet.cols,
        pallet_occupied=dict(pallet.occupied),
        pallet_uncertain=dict(pallet.uncertain),
        reject_bin_count=bin_.count,
        reject_bin_capacity=bin_.capacity,
        in_flight=in_flight,
        questions=tuple((q.part_id, q.where, q.text) for q in controller.questions),
        acc_processed=base.get("done", 0) + c.parts_done,
        acc_defective=base.get("reject", 0) + c.reject,
        acc_consumed=base.get("done", 0)
        + base.get("lost", 0)
        + c.parts_done
        + c.lost
        + (1 if in_flight else 0),
        state_cumulative_s=tuple(
            tuple(by_mode.get((mode, st), 0.0) if mode and st else 0.0 for st in range(max(State) + 1))
            for mode in range(max(UnitMode) + 1)
        ),
        acc_time_s=sum(by_mode.values()),
        design_speed_ppm=60.0 / ideal_cycle_s if ideal_cycle_s else 0.0,
        alarm_history=history.recent if history is not None else (),
    )
