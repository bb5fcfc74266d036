"""Production orders from the line PLC: the staged numbers turned into an order request (the one table's rules),
and a served cell ordered by clients we did not write, node-opcua (OPC 30050 SetProduct / SetParameter + Start)
and mbpoll (the Modbus order registers + CntrlCmd Start): each order completes a short lot with the twin
agreeing with the trace, each refused one answers its reason to the PLC and shows it in the HMI; and a
changeover ordered by node-opcua, a lot of ka-20 then one of ka-26."""

from __future__ import annotations

import json
import shutil
import time
from types import SimpleNamespace

import pytest
import sqlalchemy.exc
from loop_ticks import LoopTicks
from served_service import check_changeover, served_service
from test_opcua_packml import _client_certificate, needs_node_client, start_node_client
from test_packtags_servers import _Browser, _mbpoll, _ref, _registers
from test_restart import assert_twin_equals_db

from cell.core.packml import Command, State
from cell.orders import OrderRefused
from cell.packtags import modbus_map as mm
from cell.packtags import plc_orders
from cell.packtags.modbus_server import PackTagsModbus
from cell.servers import Listen
from cell.trace import TraceDB

PRODUCTS = {1: "ka-real", 20: "ka-20"}
QUICK = {"model": {"train_synthetic_images": 6}}  # the order path is under test, not the classifier


def test_the_staged_numbers_become_the_order_request_every_source_hands_the_desk():
    raw = plc_orders.order_request({"recipe": 20.0, "lot_id": 4711.0, "quantity": 5.0}, PRODUCTS)
    assert raw == {"recipe": "ka-20", "lot_id": "4711", "quantity": 5}


@pytest.mark.parametrize(
    "staged, field, words",
    [
        ({"lot_id": 1.0, "quantity": 5.0}, "recipe", "no ProductID given (OPC UA SetProduct ProductID, Modbus OrderProductID)"),
        ({"recipe": 7.0, "lot_id": 1.0, "quantity": 5.0}, "recipe", "ProductID 7 is no product of this cell (plc_orders.products: 1 ka-real, 20 ka-20)"),
        ({"recipe": 1.0, "quantity": 5.0}, "lot_id", "no Lot given (OPC UA Parameter ID 2, Modbus OrderLotNumber)"),
        ({"recipe": 1.0, "lot_id": 47.5, "quantity": 5.0}, "lot_id", "Lot 47.5 is not a whole number"),
        ({"recipe": 1.0, "lot_id": 2.0**24, "quantity": 5.0}, "lot_id", "Lot 16777216 is not in 1..16777215"),
        ({"recipe": 1.0, "lot_id": 1.0}, "quantity", "no TargetParts given (OPC UA Parameter ID 3, Modbus OrderQuantity)"),
        ({"recipe": 1.0, "lot_id": 1.0, "quantity": float("nan")}, "quantity", "TargetParts nan is not a whole number"),
    ],
)  # fmt: skip
def test_a_missing_or_wrong_number_is_refused_naming_the_field_and_where_it_came_from(staged, field, words):
    with pytest.raises(OrderRefused) as exc:
        plc_orders.order_request(staged, PRODUCTS)
    assert exc.value.field == field and words in exc.value.reason


def test_every_order_field_has_one_row_and_a_register_of_the_modbus_map():
    assert [t.field for t in plc_orders.ORDER_TAGS] == ["recipe", "lot_id", "quantity"]
    for tag in plc_orders.ORDER_TAGS:
        reg = mm.BY_NAME[tag.modbus]
        assert reg.access == "rw" and reg.words == 2  # DINT-sized, as TR88's ProductID
    assert set(mm.ORDER_REFUSED_BY_FIELD) == {*plc_orders.BY_FIELD, "order"}
    # credentials: the order registers are command registers, behind the same write gate
    section = SimpleNamespace(device_id=1, writes_enabled=True, allowed_writers=["127.0.0.1"])
    gate = PackTagsModbus(None, "127.0.0.1", 0, section=section)
    first = mm.BY_NAME["OrderProductID"].address
    assert gate.write_refusal("127.0.0.1", first, 6) is None
    assert gate.write_refusal("127.0.0.9", first, 6) == (
        1,
        "client 127.0.0.9 is not in packtags_modbus.allowed_writers",
    )
    assert gate.write_refusal("127.0.0.1", first, 7)[0] == 2  # one past OrderQuantity
    assert (
        "OPC 30050" in plc_orders.format_table()
        and "Command.Product[0].ProductID" in plc_orders.format_table()
    )


class _Alarms:
    def __init__(self) -> None:
        self.open: dict[str, str] = {}

    def link_alarm(self, code: str, message: str | None) -> None:  # as cell.runner.alarms.AlarmBook
        if message is None:
            self.open.pop(code, None)
        else:
            self.open.setdefault(code, message)


def test_a_plc_start_reads_the_offer_outside_the_runners_loop(tmp_path):
    """What may be ordered can take a fraction of a second to recompute (every recipe compiled after a release
    changed): a PLC's Start reads it in a worker thread while the runner's loop goes on."""
    import asyncio
    import threading

    from cell.orders import OrderBook
    from cell.ports.hub import Hub
    from cell.recipe_offer import Offer
    from cell.service import OrderDesk

    TraceDB(tmp_path / "cell.db", cell_id="c").close()
    book = OrderBook(tmp_path / "cell.db", "c")
    read_in: list[threading.Thread] = []

    def slow_offer() -> Offer:
        read_in.append(threading.current_thread())
        time.sleep(0.3)
        return Offer(("ka-real",))

    controller = SimpleNamespace(
        trace=SimpleNamespace(part_counts=lambda exclude_lot: {}),
        settings=SimpleNamespace(lot_id="L"),
        on_progress=None,
    )

    async def main():
        hub = Hub(controller)
        hub.plc_orders = plc_orders.PlcOrders(
            OrderDesk(book, slow_offer, lambda lot: False), PRODUCTS, _Alarms()
        )
        hub.stage_order({"recipe": 1.0, "lot_id": 9.0, "quantity": 2.0}, "opcua:plc")
        async with LoopTicks(0.01) as ticks:
            outcome = await hub.start_order("opcua:plc")
        return outcome, ticks.count, threading.current_thread()

    try:
        outcome, ticks, loop_thread = asyncio.run(main())
    finally:
        book.close()
    assert outcome.text == "order 1 queued: lot 9, ka-real x 2"
    assert read_in and loop_thread not in read_in
    assert ticks >= 5, f"the loop ran {ticks} times in the 0.3 s the offer took"


def test_a_start_takes_what_its_source_staged_and_a_refusal_is_the_warning_until_an_order_is_taken(tmp_path):
    from cell.orders import OrderBook
    from cell.recipe_offer import Offer
    from cell.service import OrderDesk

    TraceDB(tmp_path / "cell.db", cell_id="c").close()
    book = OrderBook(tmp_path / "cell.db", "c")
    alarms = _Alarms()
    plc = plc_orders.PlcOrders(OrderDesk(book, Offer(("ka-real",)), lambda lot: False), PRODUCTS, alarms)
    try:
        plc.stage("opcua:plc", {"recipe": 20.0, "lot_id": 7.0})  # ka-20: not qualified on this cell
        plc.stage("opcua:plc", {"quantity": 4.0})
        assert not plc.has_staged("modbus:10.0.0.5")  # each source stages its own
        refused = plc.start("opcua:plc")
        assert refused.order is None and refused.refusal.field == "recipe" and not plc.has_staged("opcua:plc")
        assert alarms.open["PLC_ORDER_REFUSED"].startswith(
            "order from opcua:plc refused: recipe: 'ka-20' is not"
        )
        assert book.open_orders() == []  # nothing half-written
        plc.stage("opcua:plc", {"recipe": 1.0, "lot_id": 7.0, "quantity": 4.0})
        taken = plc.start("opcua:plc")
        assert taken.text == "order 1 queued: lot 7, ka-real x 4" and alarms.open == {}
        assert [(o.lot_id, o.source) for o in book.queued()] == [("7", "opcua:plc")]
        assert plc.product_id("ka-real") == 1 and plc.product_id("ka-15") == 0

        class Broken:
            def submit(self, raw, source, offer=None):
                raise sqlalchemy.exc.OperationalError("INSERT", {}, OSError("disk I/O error"))

        plc.desk = Broken()
        plc.stage("modbus:10.0.0.5", {"recipe": 1.0, "lot_id": 8.0, "quantity": 4.0})
        failed = plc.start("modbus:10.0.0.5")
        assert failed.refusal.field == "order" and "could not record it" in failed.text
        assert mm.ORDER_REFUSED_BY_FIELD[failed.refusal.field] == 5
    finally:
        book.close()


def test_opc_ua_parameters_are_taken_by_their_order_ids_or_not_at_all():
    from cell.packtags.opcua_server import PackTagsOpcUa

    def p(id_, value):
        return SimpleNamespace(ID=id_, Value=value)  # as asyncua decodes a PackMLDescriptorDataType

    assert PackTagsOpcUa._order_parameters([p(2, 4711.0), p(3, 5.0)]) == {"lot_id": 4711.0, "quantity": 5.0}
    assert PackTagsOpcUa._order_parameters([]) == {}
    assert PackTagsOpcUa._order_parameters([p(2, 4711.0), p(4, 50.0)]) is None  # RobotSpeed: no order field
    assert PackTagsOpcUa._order_parameters([p(2, "4711")]) is None
    assert PackTagsOpcUa._order_parameters(p(2, 4711.0)) is None  # not an array
    product = SimpleNamespace(ProductID=20, ProcessVariables=[p(3, 5.0)], Ingredients=[])
    assert PackTagsOpcUa._product_fields([product]) == {"recipe": 20.0, "quantity": 5.0}
    assert PackTagsOpcUa._product_fields([product, product]) is None  # one product at a time
    assert PackTagsOpcUa._product_fields([SimpleNamespace(ProductID=1, ProcessVariables=[p(9, 1.0)])]) is None


def _hmi_alarms(base: str) -> dict[str, str]:
    op = _Browser(base)
    op.login("viewer", "viewer")
    return {a["code"]: a["message"] for a in json.loads(op.get("api/packtags"))["alarms"]}


def _finish(cell, service, tmp_path, parts_of: dict[str, int]) -> None:
    """Reset (the operator's), the lots run one after the other and complete, and the twin agrees with the
    trace."""
    c = cell.controller
    cell.call(lambda: c.send(Command.RESET, source="test"))
    cell.wait_for(lambda: service.lots_done == list(parts_of), 60, f"lots {list(parts_of)} complete")
    cell.wait_state(State.IDLE)
    cell.call(lambda: c.trace.flush())
    assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db")
    with TraceDB(tmp_path / "cell.db", readonly=True) as db:
        lots = {x.lot_id: x for x in db.lots()}
        for lot, parts in parts_of.items():
            assert lots[lot].end_state == "complete" and lots[lot].target_parts == parts
            assert sum(1 for p in db.parts(lot) if p.status == "done") == parts


@pytest.mark.slow  # a served cell, node-opcua's two sessions and a 3-part lot: several seconds
@needs_node_client
def test_node_opcua_orders_a_lot_by_set_product_set_parameter_and_start(tmp_path):
    cert, key = _client_certificate(tmp_path)
    sections = {**QUICK, "opcua": {"certificate_dir": str(tmp_path / "pki")}}
    node = start_node_client("order_cell.js", cert, key)
    try:
        listen = Listen(opcua="127.0.0.1:0", hmi="127.0.0.1:0")
        with served_service(tmp_path, listen, sections=sections) as (cell, service):
            stdout, stderr = node.communicate(cell.urls["opcua"] + "\n", timeout=120)
            assert node.returncode == 0, stdout[-3000:] + stderr[-3000:]
            out = json.loads(stdout.strip().splitlines()[-1])
            hmi = _hmi_alarms(cell.urls["hmi"])
            _finish(cell, service, tmp_path, {"4711": 3, "4714": 2})
            orders = cell.call(lambda: service.book.recent())
    finally:
        node.kill()
        node.wait()
    o = out["orders"]
    # the accepted order: staged, then Start queued it through the order desk
    assert o["accepted"]["setProduct"] == o["accepted"]["setParameter"] == o["accepted"]["start"] == "Good"
    assert o["accepted"]["result"] == "Start: order 1 queued: lot 4711, ka-real x 3"
    assert o["accepted"]["warnings"] == []  # an accepted order clears the last refusal's warning
    assert [(x.lot_id, x.recipe, x.quantity, x.source, x.state) for x in orders] == [
        ("4714", "ka-real", 2, "opcua:operator", "complete"),
        ("4711", "ka-real", 3, "opcua:operator", "complete"),
    ]  # the refused ones were queued nowhere
    # the TR88 tags: written in one Write with the Start, taken (and emptied) by it
    assert o["tr88"]["write"] == ["Good"] * 4
    assert (
        o["tr88"]["result"] == "Start: order 2 queued: lot 4714, ka-real x 2"
        and o["tr88"]["productAfter"] == 0
    )
    # refused: the StatusCode, the reason in CommandResult and in Admin.Warning[]
    unknown = o["unknownProduct"]
    assert unknown["setProduct"] == "Good" and unknown["start"] == "BadInvalidArgument"
    assert unknown["result"].startswith("Start: refused: recipe: ProductID 99 is no product of this cell")
    assert any("order from opcua:operator refused: recipe: ProductID 99" in w for w in unknown["warnings"])
    dup = o["duplicateLot"]
    assert dup["start"] == "BadInvalidArgument"
    assert dup["result"] == "Start: refused: lot_id: 4711 is already a lot or an order of this cell"
    assert o["badQuantity"]["start"] == "BadInvalidArgument"
    assert "quantity: TargetParts 2.5 is not a whole number" in o["badQuantity"]["result"]
    assert out["setParameterRobotSpeed"] == "BadInvalidArgument"
    # the HMI shows the last refusal (the status bar's first alarm, the alarms list)
    assert "quantity: TargetParts 2.5" in hmi["PLC_ORDER_REFUSED"]
    # credentials: a viewer may neither stage nor start an order
    assert "BadUserAccessDenied" in out["viewerSetProduct"] and "BadUserAccessDenied" in out["viewerStart"]


@pytest.mark.slow  # a served cell, node-opcua and two 3-part lots of two recipes: several seconds
@needs_node_client
def test_node_opcua_orders_ka_20_then_ka_26_and_the_cell_changes_over(tmp_path):
    """The PLC orders a ka-20 lot (ProductID 20), resets the unit, watches the lot to its end, then orders a
    ka-26 lot (ProductID 26): the cell purges the feeder, asks for the pallet exchange (the simulated
    operator confirms it), and the second lot completes; the twin agrees with the trace."""
    cert, key = _client_certificate(tmp_path)
    sections = {**QUICK, "opcua": {"certificate_dir": str(tmp_path / "pki")}}
    node = start_node_client("changeover_cell.js", cert, key, "20:2001:3", "26:2601:3")
    try:
        with served_service(tmp_path, Listen(opcua="127.0.0.1:0"), sections=sections, recipe="ka-20") as (
            cell,
            service,
        ):
            stdout, stderr = node.communicate(cell.urls["opcua"] + "\n", timeout=300)
            assert node.returncode == 0, stdout[-3000:] + stderr[-3000:]
            out = json.loads(stdout.strip().splitlines()[-1])
            cell.wait_for(lambda: service.lots_done == ["2001", "2601"], 30, "both lots complete")
            cell.wait_state(State.IDLE)
            cell.call(lambda: cell.controller.trace.flush())
            assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db")
    finally:
        node.kill()
        node.wait()
    first, second = out["orders"]
    assert first["result"] == "Start: order 1 queued: lot 2001, ka-20 x 3" and first["reset"] == "Good"
    assert second["result"] == "Start: order 2 queued: lot 2601, ka-26 x 3"
    assert all(o[k] == "Good" for o in (first, second) for k in ("setProduct", "setParameter", "start"))
    assert "Execute" in first["seen"] and "Execute" in second["seen"]  # each lot ran, then rested in Idle
    assert second["processed"] - first["processed"] == 3
    check_changeover(tmp_path / "cell.db", {"2001": "ka-20", "2601": "ka-26"}, 3, "opcua:operator")


def _order_registers(port: int, product: int, lot: int, quantity: int) -> None:
    words = [w for n in (product, lot, quantity) for w in mm.encode(mm.BY_NAME["OrderQuantity"], n)]
    r = _mbpoll(port, "-r", str(_ref("OrderProductID")), "127.0.0.1", *map(str, words))
    assert r.returncode == 0, r.stderr


def _start(port: int) -> dict[int, int]:
    """CntrlCmd Start + CmdChangeRequest (mbpoll), then the registers once the cell has taken it."""
    r = _mbpoll(port, "-r", str(_ref("CntrlCmd")), "127.0.0.1", str(int(Command.START)), "1")
    assert r.returncode == 0, r.stderr
    t_end = time.monotonic() + 20
    while time.monotonic() < t_end:
        regs = _registers(_mbpoll(port, "-r", "101", "-c", str(mm.SIZE - 100), "127.0.0.1").stdout)
        if regs[_ref("CmdChangeRequest")] == 0:
            # the status read after the handshake was seen: one read before it may predate the command
            return regs | _registers(_mbpoll(port, "-r", "1", "-c", "24", "127.0.0.1").stdout)
        time.sleep(0.05)
    raise AssertionError("the cell did not take the Start")


def _u32(regs: dict[int, int], name: str) -> int:
    return int(mm.decode(mm.BY_NAME[name], [regs[_ref(name)], regs[_ref(name) + 1]]))


@pytest.mark.slow  # a served cell, mbpoll runs and a 3-part lot: a few seconds
@pytest.mark.skipif(shutil.which("mbpoll") is None, reason="needs mbpoll (sh scripts/install-system-deps.sh)")
def test_mbpoll_orders_a_lot_by_the_order_registers_and_start(tmp_path):
    listen = Listen(packtags_modbus="127.0.0.1:0", hmi="127.0.0.1:0")
    with served_service(tmp_path, listen, sections=QUICK) as (cell, service):
        port = int(cell.urls["packtags_modbus"].rsplit(":", 1)[1])
        # a product the cell does not know: refused, nothing queued, the reason readable
        _order_registers(port, 99, 4712, 3)
        regs = _start(port)
        assert (
            regs[_ref("CmdResult")] == 4 and regs[_ref("OrderResult")] == mm.ORDER_REFUSED_BY_FIELD["recipe"]
        )
        assert regs[_ref("WarningCount")] == 1 and regs[_ref("FirstAlarm")] == 602  # PLC_ORDER_REFUSED
        assert "ProductID 99 is no product" in _hmi_alarms(cell.urls["hmi"])["PLC_ORDER_REFUSED"]
        # the order: queued with its id; the order registers back at 0, the warning cleared
        _order_registers(port, 1, 4711, 3)
        regs = _start(port)
        assert (regs[_ref("CmdResult")], regs[_ref("OrderResult")], _u32(regs, "OrderID")) == (1, 1, 1)
        assert [_u32(regs, t.modbus) for t in plc_orders.ORDER_TAGS] == [0, 0, 0]
        assert regs[_ref("WarningCount")] == 0
        # the same lot again: refused by the order's own check
        _order_registers(port, 1, 4711, 3)
        regs = _start(port)
        assert (
            regs[_ref("CmdResult")] == 4 and regs[_ref("OrderResult")] == mm.ORDER_REFUSED_BY_FIELD["lot_id"]
        )
        why = _hmi_alarms(cell.urls["hmi"])["PLC_ORDER_REFUSED"]
        assert (
            why
            == "order from modbus:127.0.0.1 refused: lot_id: 4711 is already a lot or an order of this cell"
        )
        # a Start with the order registers at 0 is the plain Start: refused in Stopped by the state table
        regs = _start(port)
        assert regs[_ref("CmdResult")] == 2 and cell.controller.state == State.STOPPED
        _finish(cell, service, tmp_path, {"4711": 3})
        orders = cell.call(lambda: service.book.recent())
    assert [(x.lot_id, x.source, x.state) for x in orders] == [("4711", "modbus:127.0.0.1", "complete")]
