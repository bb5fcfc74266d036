"""Production orders from the line PLC: which PackML input carries which order field (:data:`ORDER_TAGS`, the one
table; ``python -m cell.packtags.plc_orders`` prints it), and the fields a PLC staged turned into an order.

A PLC stages an order's fields (OPC 30050 ``SetProduct`` / ``SetParameter``, the TR88 tags ``Command.Product`` /
``Command.Parameter`` of the OPC UA server, or the Modbus order registers of ``cell.packtags.modbus_map``), then
commands Start. A served cell (``cell serve``) turns the staged fields into an
order request and hands it to the service's order desk, the same ``check_request`` / ``OrderBook`` path as the
HMI's and the MES API's, with the source ``opcua:USER`` or ``modbus:ADDRESS``. The PLC's Start queues the order;
the service starts it from Idle as it starts every order. A refused order is queued nowhere: the reason goes back
to the PLC (the method's StatusCode and ``Command.CommandResult``, the Modbus ``OrderResult`` register) and is
shown as the warning ``PLC_ORDER_REFUSED`` (HMI, ``Admin.Warning[]``, Modbus ``FirstAlarm``). A Start with
nothing staged stays the plain PackML Start (it resumes a stopped lot).

Where the specifications leave the mapping open (OPC 30050 and ISA-TR88.00.02 carry numbers, the cell's lots and
recipes have names), the table's choices are: the product is a number the cell config maps to a recipe
(``plc_orders.products``), the lot is a whole number whose decimal digits are the lot id, both parameters take
the IDs ``Status.Parameter[]`` reports them by (``cell.ports.snapshot.PARAMETER_IDS``).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import structlog
from sqlalchemy.exc import SQLAlchemyError

from cell.orders import MAX_QUANTITY, OrderOutcome, OrderRefused
from cell.ports.snapshot import PARAMETER_IDS

if TYPE_CHECKING:
    from cell.recipe_offer import Offer

log = structlog.get_logger("cell.plc_orders")

#: The largest whole number a Float (``PackMLDescriptorDataType.Value``, IEEE 754 single) holds exactly.
LOT_NUMBER_MAX = 2**24 - 1
REFUSED_ALARM = "PLC_ORDER_REFUSED"  # cell.core.alarm_actions


@dataclass(frozen=True)
class OrderTag:
    """Where one field of an order comes from on each of the PLC's ways in."""

    field: str  # the order's field (cell.orders.OrderRequest)
    name: str  # the PLC's name of it
    parameter_id: int | None  # PackMLDescriptorDataType.ID it is sent with (None: not a parameter)
    opcua: str  # OPC 30050 v1.01
    tr88: str  # ISA-TR88.00.02-2015 PackTags
    modbus: str  # the register (cell.packtags.modbus_map)
    rule: str  # how the PLC's number becomes the field


_PARAMETERS = (
    "SetParameter(Parameter[]) (6.7.17), Start(Parameter[]) (6.7.10) or SetProduct's "
    "Product[0].ProcessVariables[] (6.7.4, 6.5.6): PackMLDescriptorDataType (6.5.4) ID {id}, Value Float"
)

#: The one table of a PLC order's fields.
ORDER_TAGS: tuple[OrderTag, ...] = (
    OrderTag(
        "recipe",
        "ProductID",
        None,
        "SetProduct(Product[]) (6.7.4): one PackMLProductDataType (6.5.6), its ProductID Int32",
        "Command.Product[0].ProductID (DINT); over OPC UA the cell's Command.Product",
        "OrderProductID",
        "the recipe the cell config's plc_orders.products names for that number",
    ),
    OrderTag(
        "lot_id",
        "Lot",
        PARAMETER_IDS["Lot"],
        _PARAMETERS.format(id=PARAMETER_IDS["Lot"]),
        f"Command.Parameter[].Value (REAL) with ID {PARAMETER_IDS['Lot']}; over OPC UA the cell's Command.Parameter",
        "OrderLotNumber",
        f"a whole number 1..{LOT_NUMBER_MAX} (exact in a Float); the lot id is its decimal digits",
    ),
    OrderTag(
        "quantity",
        "TargetParts",
        PARAMETER_IDS["TargetParts"],
        _PARAMETERS.format(id=PARAMETER_IDS["TargetParts"]),
        f"Command.Parameter[].Value (REAL) with ID {PARAMETER_IDS['TargetParts']} (or Command.Product[0]."
        "ProcessVariables[])",
        "OrderQuantity",
        f"a whole number of parts (the order's own check: 1..{MAX_QUANTITY})",
    ),
)
BY_FIELD: Mapping[str, OrderTag] = {t.field: t for t in ORDER_TAGS}
BY_PARAMETER_ID: Mapping[int, OrderTag] = {t.parameter_id: t for t in ORDER_TAGS if t.parameter_id}


def _whole(tag: OrderTag, value: float) -> int:
    if not math.isfinite(value) or not float(value).is_integer():
        raise OrderRefused(tag.field, f"{tag.name} {value:g} is not a whole number ({_where(tag)})")
    return int(value)


def _where(tag: OrderTag) -> str:
    where = "SetProduct ProductID" if tag.parameter_id is None else f"Parameter ID {tag.parameter_id}"
    return f"OPC UA {where}, Modbus {tag.modbus}"


def order_request(staged: Mapping[str, float], products: Mapping[int, str]) -> dict:
    """The order a PLC staged (order field -> the PLC's number), as the raw request every source hands to
    ``cell.orders.check_request``; raises :class:`OrderRefused` naming the field a number is missing or wrong."""
    raw: dict = {}
    for tag in ORDER_TAGS:
        value = staged.get(tag.field)
        if value is None:
            raise OrderRefused(tag.field, f"no {tag.name} given ({_where(tag)})")
        n = _whole(tag, value)
        if tag.field == "recipe":
            if n not in products:
                known = ", ".join(f"{k} {v}" for k, v in sorted(products.items())) or "none configured"
                raise OrderRefused(
                    "recipe", f"ProductID {n} is no product of this cell (plc_orders.products: {known})"
                )
            raw["recipe"] = products[n]
        elif tag.field == "lot_id":
            if not 1 <= n <= LOT_NUMBER_MAX:
                raise OrderRefused("lot_id", f"Lot {n} is not in 1..{LOT_NUMBER_MAX} ({_where(tag)})")
            raw["lot_id"] = str(n)
        else:
            raw[tag.field] = n
    return raw


@dataclass
class PlcOrders:
    """The PLC's way to the order desk of a served cell (in the runner's loop): what each source has staged for
    its next Start, and the order that Start makes."""

    desk: object  # cell.service.OrderDesk
    products: Mapping[int, str]  # ProductID -> recipe (plc_orders.products)
    alarm_book: object  # the runner's cell.runner.alarms.AlarmBook (the refusal's warning)
    staged: dict[str, dict[str, float]] = field(default_factory=dict)  # source -> order field -> number

    def stage(self, source: str, values: Mapping[str, float]) -> None:
        """Record order fields (order field -> the PLC's number) for ``source``'s next Start."""
        self.staged.setdefault(source, {}).update(values)
        log.info("plc_orders.staged", source=source, **{k: v for k, v in values.items()})

    def has_staged(self, source: str) -> bool:
        return bool(self.staged.get(source))

    def current_offer(self) -> Offer:
        """What may be ordered now (the desk's offer; it may read the recipe files and the trace: safe to ask
        from any thread)."""
        return self.desk.current_offer()

    def start(self, source: str, offer: Offer | None = None) -> OrderOutcome:
        """``source``'s Start: its staged fields (taken, whatever comes of them) become an order of the desk.
        ``offer``: what may be ordered, as read outside the runner's loop (else the desk reads it)."""
        values = self.staged.pop(source, {})
        try:
            try:
                order = self.desk.submit(order_request(values, self.products), source, offer)
            except (SQLAlchemyError, OSError) as exc:  # the book's transaction rolled back: nothing queued
                raise OrderRefused("order", f"the order book could not record it: {exc}") from exc
        except OrderRefused as exc:
            outcome = OrderOutcome(None, exc)
            self.alarm_book.link_alarm(REFUSED_ALARM, None)  # a new refusal replaces the last one's message
            self.alarm_book.link_alarm(REFUSED_ALARM, f"order from {source} refused: {exc}")
            log.warning("plc_orders.refused", source=source, field=exc.field, reason=exc.reason)
        else:
            outcome = OrderOutcome(order, None)
            self.alarm_book.link_alarm(REFUSED_ALARM, None)
            log.info("plc_orders.queued", source=source, order=order.order_id, lot=order.lot_id)
        return outcome

    def product_id(self, recipe: str) -> int:
        """The ProductID of ``recipe`` (0: the cell config gives it none)."""
        return next((pid for pid, name in sorted(self.products.items()) if name == recipe), 0)


def format_table() -> str:
    """:data:`ORDER_TAGS` as text."""
    lines = []
    for t in ORDER_TAGS:
        lines += [
            f"{t.field} <- {t.name}" + (f" (Parameter ID {t.parameter_id})" if t.parameter_id else ""),
            f"  OPC 30050: {t.opcua}",
            f"  TR88:      {t.tr88}",
            f"  Modbus:    {t.modbus}",
            f"  rule:      {t.rule}",
        ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(format_table())
