"""The PackML acting states' work (Resetting, Starting, Holding, Stopping, Clearing, ...) and the reconcile."""

from __future__ import annotations

import contextlib
import time
from typing import TYPE_CHECKING, Protocol

from adapters.errors import DeviceError
from adapters.protocols import Light
from cell.core.packml import State
from cell.core.workflow import Finding, Inspect, Place, Reject

if TYPE_CHECKING:
    from collections.abc import Awaitable

    from structlog.typing import FilteringBoundLogger

    from cell.core.packml import PackMLMachine
    from cell.core.workflow import InFlight, Workflow
    from cell.runner.alarms import AlarmBook
    from cell.runner.devices import Devices
    from cell.runner.lookahead import LookAhead
    from cell.runner.operator import OperatorDesk
    from cell.runner.settings import CellPoses, RunSettings
    from cell.trace import TracePort


class ActingRunner(Protocol):
    """What the acting states' work uses of the runner."""

    machine: PackMLMachine
    devices: Devices
    core: Workflow
    trace: TracePort
    settings: RunSettings
    poses: CellPoses
    look: LookAhead
    alarm_book: AlarmBook
    actions: OperatorDesk
    recipe_name: str
    recipe_digest: str
    model_version: str | None
    reconcile_pending: bool
    lot_complete: bool  # set: Completing closed the lot

    @property
    def in_flight(self) -> InFlight | None: ...

    def ensure_lot(self) -> None: ...

    async def guard(self, coro: Awaitable[None]) -> None: ...

    async def perform(self, action: Inspect | Place | Reject) -> None: ...


class ActingStates:
    """The work of each acting state, and the reconcile that asks the part-present sensor where the washer in
    flight is."""

    def __init__(self, runner: ActingRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
        self._log = log

    async def act(self, st: State) -> None:
        work = {
            State.RESETTING: self._resetting,
            State.STARTING: self._starting,
            State.STOPPING: self._stopping,
            State.ABORTING: self._aborting,
            State.CLEARING: self._clearing,
            State.HOLDING: self._holding,
            State.SUSPENDING: self._suspending,
            State.UNHOLDING: self._noop,
            State.UNSUSPENDING: self._noop,
            State.COMPLETING: self._completing,
        }[st]
        before = self.runner.machine.state
        if st == State.ABORTING:
            await work()  # aborting must not fail into itself
        else:
            await self.runner.guard(work())
        if self.runner.machine.state == before:
            self.runner.machine.event("SC")

    async def _noop(self) -> None:
        return None

    async def _resetting(self) -> None:
        d, s = self.runner.devices, self.runner.settings
        await self.light(Light.AMBER)
        await d.robot.state()  # a robot whose state is unknown must report before it moves
        await d.feeder.init()
        await d.robot.set_speed(s.speed_pct)
        await d.robot.move_to(self.runner.poses.safe)
        # never open the fingers on a washer nobody accounted for: where is the washer in flight?
        await self.reconcile()
        if self.runner.in_flight is None:
            await d.robot.gripper(open_=not s.grip_with_open)  # fingers in the "not holding" position

    async def _starting(self) -> None:
        self.runner.ensure_lot()
        self.runner.core.decision = self.runner.core.target = None
        await self.light(Light.GREEN)

    async def _holding(self) -> None:
        await self.runner.look.settle()
        await self.light(Light.AMBER)

    async def _suspending(self) -> None:
        await self.runner.look.settle()
        await self.light(Light.AMBER)
        await self.runner.devices.robot.move_to(self.runner.poses.safe)

    async def _stopping(self) -> None:
        await self.runner.look.settle()
        await self._finish_in_flight()
        await self.runner.devices.robot.move_to(self.runner.poses.safe)
        await self.light(Light.OFF)

    async def _finish_in_flight(self) -> None:
        self.runner.core.stopping = True
        try:
            # A held washer is finished, never abandoned: inspect it if needed, then pallet or reject bin.
            if self.runner.reconcile_pending:
                await self.reconcile()
            while self.runner.in_flight is not None:
                action = self.runner.core.next_action()
                if isinstance(action, Inspect | Place | Reject):
                    await self.runner.perform(action)
                else:
                    break
        finally:
            self.runner.core.stopping = False

    async def _aborting(self) -> None:
        await self.runner.look.cancel()
        with contextlib.suppress(DeviceError):
            await self.light(Light.RED, buzzer=True)

    async def _clearing(self) -> None:
        d = self.runner.devices
        await d.feeder.reset()
        st = await d.robot.state()
        if st.estop or not st.power_on:
            raise DeviceError(d.robot.name, "cannot clear: E-stop pressed or power off", code=st.error_code)
        await self.reconcile()
        await self.light(Light.OFF)

    async def reconcile(self) -> None:
        """Where is the washer in flight? Ask the part-present sensor; trace what the core concludes."""
        inputs = await self.runner.devices.io.read_inputs()
        self.runner.reconcile_pending = False
        if self.runner.core.in_flight is None and inputs.part_present:
            self.runner.ensure_lot()  # a found washer belongs to this lot
        for finding in self.runner.core.reconcile(inputs.part_present):
            self._trace_finding(finding)

    def _trace_finding(self, f: Finding) -> None:
        lot = self.runner.settings.lot_id
        self._log.warning("cell.reconciled", kind=f.kind, part=f.part_id, message=f.message)
        if f.kind == "found":
            with self.runner.trace.transaction():
                self.runner.trace.new_part(
                    lot,
                    part_id=f.part_id,
                    recipe_name=self.runner.recipe_name,
                    recipe_digest=self.runner.recipe_digest,
                    model_version=self.runner.model_version,
                    status="found_in_gripper",
                )
                self.runner.trace.set_gripper(f.part_id)
            self.runner.alarm_book.alarm("PART_FOUND", "warning", f.message)
            self.runner.alarm_book.clear()
        elif f.kind == "pick_confirmed":
            intent = self.runner.trace.physical_state().open_intent
            fields = dict(intent.detail or {}) if intent is not None else {}
            pick_lot = intent.lot_id if intent is not None else lot
            with self.runner.trace.transaction():
                if not self._part_recorded(f.part_id):
                    self.runner.trace.new_part(pick_lot, part_id=f.part_id, **fields)
                self.runner.trace.settle_intent("picked")
        elif f.kind == "continues":
            if self.runner.trace.physical_state().open_intent is not None:
                self.runner.trace.settle_intent("not_done")
        elif f.kind == "pick_missed":
            self.runner.trace.settle_intent("missed")
        elif f.kind == "ask":
            with self.runner.trace.transaction():
                self.runner.trace.settle_intent("asked")
                self.runner.trace.update_part(f.part_id, status="unconfirmed")
            code = "PLACE_UNCONFIRMED" if f.question.where == "slot" else "REJECT_UNCONFIRMED"
            self.runner.alarm_book.alarm(
                code, "warning", f.message
            )  # what to answer, and where, is the alarm's action
            self.runner.actions.ask(f.question)
        elif f.kind == "lost":
            self.runner.trace.set_gripper(None)
            self._trace_lost(f.part_id, f.message)

    def _part_recorded(self, part_id: str) -> bool:
        try:
            self.runner.trace.part(part_id)
        except Exception:  # noqa: BLE001 - TraceError: not recorded yet
            return False
        return True

    def _trace_lost(self, part_id: str, message: str) -> None:
        self.runner.trace.update_part(part_id, verdict="lost", status="lost", t_done=time.time())
        self.runner.alarm_book.alarm("PART_LOST", "fault", message)

    async def _completing(self) -> None:
        await self.runner.look.settle()
        await self._finish_in_flight()  # a Complete command may come with a washer in the gripper
        await self.runner.devices.robot.move_to(self.runner.poses.safe)
        self.runner.trace.end_lot(self.runner.settings.lot_id, end_state="complete")
        self.runner.lot_complete = True
        await self.light(Light.OFF)

    async def light(self, light: Light, buzzer: bool = False) -> None:
        await self.runner.devices.io.set_light_tower(light, buzzer)
