"""The safe-point command queue: operator commands wait here and are performed only at a safe point."""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Protocol

from adapters.errors import DeviceError
from cell.core.packml import ACTING_STATES, Command, CommandRefused, State, UnitMode

if TYPE_CHECKING:
    from structlog.typing import FilteringBoundLogger

    from cell.core.packml import PackMLMachine
    from cell.interlock_monitor import InterlockSupervisor
    from cell.runner.alarms import AlarmBook
    from cell.runner.devices import Devices
    from cell.runner.operator import OperatorDesk

#: commands that stop a running motion at once, and the states in which the cell moves the robot
HALTING_COMMANDS = frozenset({Command.HOLD, Command.STOP, Command.ABORT})
MOTION_STATES = frozenset(
    {State.EXECUTE, State.RESETTING, State.SUSPENDING, State.STOPPING, State.CLEARING, State.COMPLETING}
)


class QueueRunner(Protocol):
    """What the command queue uses of the runner."""

    machine: PackMLMachine
    devices: Devices  # their halt, for a Hold, Stop or Abort
    interlocks: InterlockSupervisor
    actions: OperatorDesk
    alarm_book: AlarmBook


class CommandQueue:
    """Operator commands (console, HMI, PLC), queued and performed at the runner's next safe point; a Hold,
    Stop or Abort also halts a running motion at once."""

    def __init__(self, runner: QueueRunner, log: FilteringBoundLogger) -> None:
        self.runner = runner  # this part uses only what its Protocol above lists
        self._log = log
        # (command or unit mode, its future, who sent it); (None, None, None) only wakes the runner
        self._commands: asyncio.Queue[tuple[Command | UnitMode | None, asyncio.Future | None, str | None]] = (
            asyncio.Queue()
        )
        self._halting: asyncio.Task | None = None  # a halt sent for a Hold, Stop or Abort

    def empty(self) -> bool:
        return self._commands.empty()

    def wake(self) -> None:
        """Only wakes the runner (an interlock changed): the safe point applies the reaction."""
        self._commands.put_nowait((None, None, None))

    @property
    def halting(self) -> asyncio.Task | None:
        return self._halting

    def send(self, cmd: Command | UnitMode, source: str = "console") -> asyncio.Future:
        """Queue an operator command (or a unit-mode change) from ``source`` (console, hmi:USER, opcua:USER,
        modbus:ADDRESS, ...); the future resolves to None when performed or raises CommandRefused."""
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        self._commands.put_nowait((cmd, fut, source))
        if cmd in HALTING_COMMANDS and self.runner.machine.state in MOTION_STATES:
            self.halt(cmd, source)
        return fut

    def halt(self, cmd: Command, source: str) -> None:
        """Stop the arm now rather than at the next safe point: a Hold, Stop or Abort must not wait for the
        end of a long motion. A robot without ``halt`` (the in-process simulator, the legacy server) keeps
        the safe-point behaviour."""
        halt = getattr(self.runner.devices.robot, "halt", None)
        # the feeder stops on Stop and Abort (x=15); a Hold lets its motion end, as the arm's step resumes
        feeder_halt = getattr(self.runner.devices.feeder, "halt", None) if cmd != Command.HOLD else None
        if (halt is None and feeder_halt is None) or (self._halting is not None and not self._halting.done()):
            return

        async def run() -> None:
            for device, stop in (("robot", halt), ("feeder", feeder_halt)):
                if stop is None:
                    continue
                try:
                    where = await stop()
                    self._log.warning(
                        "cell.halted", device=device, command=cmd.label, source=source, at=where
                    )
                except DeviceError as exc:  # the command itself still runs at the safe point
                    self._log.error("cell.halt_failed", device=device, command=cmd.label, error=str(exc))

        self._halting = asyncio.get_running_loop().create_task(run())

    async def safe_point(self) -> None:
        self.runner.interlocks.react()  # an open interlock holds or aborts the unit before anything else happens
        self.runner.actions.perform_queued()
        if self.runner.machine.state not in (State.EXECUTE, State.HELD):
            # Held waits for Unhold (Execute traces it); a Stop or Abort instead must not lose the alarm
            self.runner.alarm_book.retry_trace_fault()
        # One command per acting state: a command queued behind Reset waits until Resetting has finished.
        while not self._commands.empty() and self.runner.machine.state not in ACTING_STATES:
            cmd, fut, source = self._commands.get_nowait()
            if cmd is None:
                continue  # a wake-up (an interlock changed): the reaction above has been applied
            label = f"mode {cmd.label}" if isinstance(cmd, UnitMode) else cmd.label
            try:
                if isinstance(cmd, UnitMode):
                    self.runner.machine.set_mode(cmd)  # refused unless the unit is at rest
                else:
                    reason = await self.runner.interlocks.refusal(cmd)
                    if reason is not None:
                        raise CommandRefused(self.runner.machine.state, cmd, reason)
                    self.runner.machine.command(cmd)
                self._log.info(
                    "cell.command", command=label, source=source, state=self.runner.machine.state.label
                )
                if not fut.done():
                    fut.set_result(None)
            except CommandRefused as exc:
                self._log.warning("cell.command_refused", command=label, source=source, reason=exc.reason)
                if not fut.done():
                    fut.set_exception(exc)

    async def wait(self, timeout_s: float | None = None) -> None:
        try:
            item = await asyncio.wait_for(self._commands.get(), timeout_s)
        except TimeoutError:
            return
        # put it back at the front: safe_point performs it
        rest = [item]
        while not self._commands.empty():
            rest.append(self._commands.get_nowait())
        for it in rest:
            self._commands.put_nowait(it)
