"""PackTags over Modbus TCP (pymodbus server) for line PLCs without OPC UA; the map is ``cell.packtags.modbus_map``.

Writes are refused (Modbus exception 1, illegal function) unless ``packtags_modbus.writes_enabled`` and the
client's address is in ``allowed_writers``; a write outside the command registers is refused with exception 2
(illegal data address). Every accepted command goes to the runner's queue with the source
``modbus:ADDRESS``; a Start with the order registers filled in queues their order instead (the map's docstring).
The status registers are refreshed whenever the hub reports a change (and every second,
for the state and mode times).
"""

from __future__ import annotations

import asyncio
import contextvars
import logging
from collections import Counter

import structlog

from cell.core.packml import Command, UnitMode
from cell.orders import OrderOutcome
from cell.packtags import modbus_map as mm
from cell.packtags import plc_orders
from cell.ports.hub import Hub, cancel_tasks
from cell.ports.snapshot import PackTags

log = structlog.get_logger("cell.packtags_modbus")
FC_READ_HOLDING = 3
WRITE_FCS = frozenset({5, 6, 15, 16, 22, 23})
_REFRESH_S = 1.0
#: Open connections one client address may hold (a PLC needs one or two).
MAX_CONNECTIONS_PER_CLIENT = 8
_peer: contextvars.ContextVar[str | None] = contextvars.ContextVar("modbus_peer", default=None)
# set in the tasks of our own register updates (which pass through the same datastore callback); a context
# variable, not a flag, so a client request handled meanwhile in another task is still checked
_internal: contextvars.ContextVar[bool] = contextvars.ContextVar("modbus_internal", default=False)


def _server_classes():
    """pymodbus' TCP server whose request handling records the client's address for the write check.

    pymodbus has no public hook that hands a request's peer to the datastore, so each new connection's
    handler gets its ``handle_request`` wrapped (whatever its signature: it changed within 3.x). Each request
    is handled in its own task, so a context variable carries the address to the datastore callback."""
    from pymodbus.server import ModbusTcpServer

    class Server(ModbusTcpServer):
        def callback_new_connection(self):
            handler = super().callback_new_connection()
            handle = handler.handle_request
            made, lost = handler.connection_made, handler.connection_lost
            counted: list[str] = []

            async def handle_request(*args, **kwargs):
                peer = handler.transport.get_extra_info("peername") if handler.transport is not None else None
                _peer.set(peer[0] if peer else None)
                await handle(*args, **kwargs)

            def connection_made(transport) -> None:
                made(transport)
                peer = transport.get_extra_info("peername")
                client = peer[0] if peer else "?"
                if self.per_client[client] >= MAX_CONNECTIONS_PER_CLIENT:
                    # a client that opens connection after connection must not use up the server
                    log.warning(
                        "packtags_modbus.connection_refused", client=client, open=self.per_client[client]
                    )
                    handler.close()
                    return
                self.per_client[client] += 1
                counted.append(client)

            def connection_lost(exc) -> None:
                for client in counted:
                    self.per_client[client] -= 1
                counted.clear()
                lost(exc)

            handler.handle_request = handle_request
            handler.connection_made = connection_made
            handler.connection_lost = connection_lost
            return handler

        def __init__(self, *args, **kwargs) -> None:
            super().__init__(*args, **kwargs)
            self.per_client: Counter[str] = Counter()  # open connections per client address

    return Server


class PackTagsModbus:
    def __init__(self, hub: Hub, host: str, port: int, *, section) -> None:
        self.hub = hub
        self.host, self.port = host, port
        self.device_id = section.device_id
        self.writes_enabled = section.writes_enabled
        self.allowed_writers = frozenset(section.allowed_writers)
        self._server = None
        self._task: asyncio.Task | None = None
        self._heartbeat = 0
        self._ack = 0
        self._pending: set[asyncio.Task] = set()
        self.refused: list[tuple[str | None, int, int, str]] = []  # (client, function, address, why)

    async def start(self) -> None:
        from pymodbus.simulator import DataType, SimData, SimDevice

        logging.getLogger("pymodbus").setLevel(logging.WARNING)
        if self.port == 0:
            from sim_adapters.modbus_sim import free_port

            self.port = free_port(self.host)
        regs = [SimData(0, count=mm.SIZE, values=0, datatype=DataType.REGISTERS)]
        device = SimDevice(id=self.device_id, simdata=regs, action=self._action)
        self._server = _server_classes()([device], address=(self.host, self.port))
        await self._server.serve_forever(background=True)
        await self._update(self.hub.snapshot())
        await self._set(
            "UnitMode", int(self.hub.controller.machine.mode)
        )  # a request starts from the current mode
        self._task = asyncio.create_task(
            self.hub.follow(
                self._update, refresh_s=_REFRESH_S, log=log, event="packtags_modbus.update_failed"
            ),
            name="packtags-modbus",
        )

    async def stop(self) -> None:
        await cancel_tasks(self._task, self._pending)
        self._task = None
        if self._server is not None:
            await self._server.shutdown()
            self._server = None

    # ------------------------------------------------------------------ registers
    async def _write(self, address: int, words: list[int]) -> None:
        token = _internal.set(True)
        try:
            await self._server.async_setValues(self.device_id, 16, address, words)
        finally:
            _internal.reset(token)

    async def _set(self, name: str, value: float) -> None:
        reg = mm.BY_NAME[name]
        await self._write(reg.address, mm.encode(reg, value))

    async def _get(self, name: str) -> float:
        reg = mm.BY_NAME[name]
        token = _internal.set(True)
        try:
            words = await self._server.async_getValues(
                self.device_id, FC_READ_HOLDING, reg.address, reg.words
            )
        finally:
            _internal.reset(token)
        return mm.decode(reg, list(words))

    async def _update(self, t: PackTags) -> None:
        self._heartbeat = (self._heartbeat + 1) & 0xFFFF
        first = t.alarms[0].number if t.alarms else 0
        values = {
            "StateCurrent": int(t.state),
            "UnitModeCurrent": int(t.unit_mode),
            "CurMachSpeed": t.cur_mach_speed_ppm,
            "MachSpeed": t.mach_speed_ppm,
            "EquipmentInterlock": (1 if t.blocked else 0) | (2 if t.starved else 0),
            "StopReason": t.stop_reason,
            "AlarmCount": len(t.faults),
            "WarningCount": len(t.warnings),
            "FirstAlarm": first,
            "Heartbeat": self._heartbeat,
            "ProdProcessedCount": t.processed,
            "ProdDefectiveCount": t.defective,
            "ProdConsumedCount": t.consumed,
            "StateCurrentTime": t.state_current_time_s,
            "ModeCurrentTime": t.mode_current_time_s,
            "ProdLostCount": t.lost,
            "TargetParts": t.target_parts,
        }
        # one block write of the status registers: a reader never sees half an update
        block = [0] * mm.BY_NAME["CntrlCmd"].address
        for name, value in values.items():
            reg = mm.BY_NAME[name]
            block[reg.address : reg.address + reg.words] = mm.encode(reg, value)
        await self._write(0, block[: mm.BY_NAME["TargetParts"].address + 2])

    async def _start_order(self, source: str) -> OrderOutcome | None:
        """A Start with order registers not all 0: their order queued or refused (``OrderResult``,
        ``OrderID``), the registers set back to 0. None: no order in them (or no order desk), a plain Start."""
        if self.hub.plc_orders is None:
            return None
        numbers = {tag.field: await self._get(tag.modbus) for tag in plc_orders.ORDER_TAGS}
        if not any(numbers.values()):
            return None
        # 0 is "not given": the refusal names the register
        self.hub.stage_order({k: float(v) for k, v in numbers.items() if v}, source)
        outcome = await self.hub.start_order(source)
        if outcome.order is not None:
            await self._set("OrderResult", 1)
            await self._set("OrderID", outcome.order.order_id)
        else:
            await self._set("OrderResult", mm.ORDER_REFUSED_BY_FIELD.get(outcome.refusal.field, 5))
            await self._set("OrderID", 0)
        for tag in plc_orders.ORDER_TAGS:
            await self._set(tag.modbus, 0)
        return outcome

    # ------------------------------------------------------------------ requests
    def write_refusal(self, client: str | None, address: int, count: int) -> tuple[int, str] | None:
        """(Modbus exception code, why) when a write from ``client`` is refused, else None."""
        if not self.writes_enabled:
            return 1, "writes are disabled (packtags_modbus.writes_enabled)"
        if client not in self.allowed_writers:
            return 1, f"client {client} is not in packtags_modbus.allowed_writers"
        if any(a not in mm.WRITABLE for a in range(address, address + count)):
            return 2, f"registers {address}..{address + count - 1} are not all command registers"
        return None

    async def _action(self, function_code, _start_address, address, count, _registers, set_values):
        from pymodbus.constants import ExcCodes

        if _internal.get() or function_code not in WRITE_FCS:
            return None
        client = _peer.get()
        refusal = self.write_refusal(client, address, count)
        if refusal is not None:
            code, why = refusal
            self.refused.append((client, function_code, address, why))
            log.warning("packtags_modbus.write_refused", client=client, address=address, reason=why)
            return ExcCodes(code)
        written = dict(zip(range(address, address + count), list(set_values or []), strict=False))
        # act after the write has landed in the registers
        task = asyncio.get_running_loop().create_task(self._after_write(client, written))
        self._pending.add(task)
        task.add_done_callback(self._pending.discard)
        return None

    async def _after_write(self, client: str | None, written: dict[int, int]) -> None:
        await asyncio.sleep(0)  # the write lands in the registers after this callback returns
        source = f"modbus:{client}"
        speed = mm.BY_NAME["MachSpeedCmd"]
        if speed.address in written:
            self.hub.set_mach_speed(mm.decode(speed, [written[speed.address]]), source)
        for request, value_reg, kind in (
            ("CmdChangeRequest", "CntrlCmd", Command),
            ("UnitModeChangeRequest", "UnitMode", UnitMode),
        ):
            if written.get(mm.BY_NAME[request].address) == 1:
                value_at = mm.BY_NAME[value_reg].address
                # the value written with the request, else the one written before it
                raw = written[value_at] if value_at in written else int(await self._get(value_reg))
                await self._change_request(request, raw, value_reg, kind, source)

    async def _change_request(self, request: str, raw: int, value_reg: str, kind, source: str) -> None:
        try:
            what = kind(raw)
        except ValueError:
            result, reason = 3, f"{raw} is no {value_reg} number"
        else:
            outcome = await self._start_order(source) if what is Command.START else None
            if outcome is not None:
                result, reason = (1, None) if outcome.order is not None else (4, outcome.text)
            else:
                reason = await self.hub.command(what, source)
                result = 2 if reason else 1
        log.info(
            "packtags_modbus.command", request=request, value=raw, source=source, result=result, reason=reason
        )
        # the status as the command left it (a state, an order's warning) before the handshake: a PLC that
        # reads the status once it sees the request taken must not read the one from before
        await self._update(self.hub.snapshot())
        self._ack = (self._ack + 1) & 0xFFFF
        await self._set("CmdResult", result)
        await self._set("CmdAck", self._ack)
        await self._set(request, 0)  # handshake: the request has been taken
