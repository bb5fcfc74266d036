"""Production orders of a served cell: what an order is, the checks it passes before it is queued, and the order
book (table ``orders`` of the cell's trace file) every source writes through.

An order is (lot id, recipe, quantity, optional due time, operator note) and names its source (``hmi:USER``,
``mes:USER``, ``opcua:USER``, ``modbus:ADDRESS``, ``cli``). On a cell whose config has ``orders.require_approved``
(the default) the recipe is an approved version (``NAME@VERSION``, or ``NAME`` for its newest approved one;
:mod:`cell.recipe_release`) and the order keeps that version. The book is the queue: orders are started first
in, first out; each one's state and the reason of a refusal or a cancellation are kept (a cancellation with
who), so a restarted service finds the order it was running and the ones still queued. What may be cancelled
is :func:`cancel_refusal`. Only the runner's loop touches the book (the web servers reach it through their
bridge).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import sqlalchemy as sa
import structlog

from cell.trace.schema import orders as orders_table
from inputs.names import LOT_ID_PATTERN

log = structlog.get_logger("cell.orders")

#: What becomes of an order: state -> the states it may go to next.
ORDER_STATES: dict[str, frozenset[str]] = {
    "queued": frozenset({"running", "refused", "cancelled"}),
    "running": frozenset({"complete", "refused", "cancelled"}),
    "complete": frozenset(),
    "refused": frozenset(),
    "cancelled": frozenset(),
}
OPEN_STATES = frozenset({"queued", "running"})
LOT_ID = LOT_ID_PATTERN  # as `cell run --lot` takes it
MAX_QUANTITY = 100_000
MAX_NOTE_CHARS = 500


class OrderRefused(ValueError):
    """An order that is not taken: ``field`` names what was wrong, ``reason`` says why (one line)."""

    def __init__(self, field: str, reason: str) -> None:
        super().__init__(f"{field}: {reason}")
        self.field = field
        self.reason = reason


@dataclass(frozen=True)
class OrderRequest:
    """What a source asks for, before the checks."""

    lot_id: str
    recipe: str
    quantity: int
    source: str
    due_t: float | None = None  # epoch seconds
    note: str = ""
    recipe_version: int | None = None  # the approved version (None: the recipe file as it is)


@dataclass(frozen=True)
class Order:
    order_id: int
    lot_id: str
    recipe: str
    quantity: int
    due_t: float | None
    note: str
    source: str
    state: str
    reason: str | None
    t_created: float
    t_started: float | None = None
    t_ended: float | None = None
    changeover_s: float | None = None
    recipe_version: int | None = None
    cancelled_by: str | None = None  # who cancelled it (the reason is ``reason``, the time ``t_ended``)

    @property
    def recipe_label(self) -> str:
        """``NAME@VERSION`` (``NAME`` when the order runs the recipe file as it is)."""
        return self.recipe if self.recipe_version is None else f"{self.recipe}@{self.recipe_version}"

    def to_dict(self) -> dict:
        return asdict(self) | {"recipe_label": self.recipe_label}


def check_request(
    raw: dict,
    source: str,
    *,
    recipes: Iterable[str],
    lots_taken: Callable[[str], bool],
    approved: Mapping[str, Sequence[int]] | None = None,
    unavailable: Mapping[str, str] | None = None,
) -> OrderRequest:
    """An order request from a form or a JSON body (``raw``), checked; raises :class:`OrderRefused` naming the
    field. ``recipes``: the recipes this cell may run; ``lots_taken(lot)``: whether a lot id is already used;
    ``approved``: each recipe's approved versions, when the cell takes only those (None: the recipe files as they
    are); ``unavailable``: approved versions (``NAME@VERSION``) that cannot run here, and why. The recipe is
    ``NAME`` or ``NAME@VERSION`` (or ``recipe_version`` beside it)."""
    lot = str(raw.get("lot_id") or "").strip()
    if not LOT_ID.fullmatch(lot) or ".." in lot:
        raise OrderRefused("lot_id", f"{lot!r} is not a lot id (letters, digits, . _ -; at most 64)")
    if lots_taken(lot):
        raise OrderRefused("lot_id", f"{lot} is already a lot or an order of this cell")
    recipe, version = _recipe_and_version(raw)
    allowed = sorted(recipes)
    if recipe not in allowed:
        raise OrderRefused(
            "recipe", f"{recipe!r} is not a qualified recipe of this cell ({', '.join(allowed)})"
        )
    if approved is not None:
        versions = sorted(approved.get(recipe, ()))
        if not versions:
            raise OrderRefused(
                "recipe",
                f"{recipe} has no approved version on this cell: an engineer qualifies and approves it first "
                "(cell recipe approve, the HMI's Recipes area)",
            )
        if version is None:
            version = versions[-1]
        elif version not in versions:
            raise OrderRefused(
                "recipe_version",
                f"{recipe}@{version} is not approved (approved: {', '.join(f'{recipe}@{v}' for v in versions)})",
            )
        why = (unavailable or {}).get(f"{recipe}@{version}")
        if why is not None:
            raise OrderRefused("recipe_version", f"{recipe}@{version} is approved but cannot run here: {why}")
    elif version is not None:
        raise OrderRefused(
            "recipe_version",
            f"this cell runs the recipe files as they are (orders.require_approved: false): order {recipe}",
        )
    try:
        quantity = int(str(raw.get("quantity", "")).strip())
    except ValueError:
        raise OrderRefused("quantity", f"{raw.get('quantity')!r} is not a whole number") from None
    if not 1 <= quantity <= MAX_QUANTITY:
        raise OrderRefused("quantity", f"{quantity} is not in 1..{MAX_QUANTITY}")
    due = raw.get("due_t")
    due_t = None
    if due not in (None, ""):
        try:
            due_t = float(due)
        except (TypeError, ValueError):
            raise OrderRefused("due_t", f"{due!r} is not a time (epoch seconds)") from None
    note = str(raw.get("note") or "")
    if len(note) > MAX_NOTE_CHARS:
        raise OrderRefused("note", f"longer than {MAX_NOTE_CHARS} characters")
    return OrderRequest(lot, recipe, quantity, source, due_t, note, version)


def _recipe_and_version(raw: dict) -> tuple[str, int | None]:
    """The recipe name and version of a request: ``recipe`` as ``NAME`` or ``NAME@VERSION``, or
    ``recipe_version`` beside it."""
    name, at, tail = str(raw.get("recipe") or "").strip().partition("@")
    given = tail if at else raw.get("recipe_version")
    if given in (None, ""):
        return name, None
    if isinstance(given, bool):
        given = "?"  # JSON true is not a version
    try:
        version = int(str(given).strip())
    except ValueError:
        raise OrderRefused("recipe_version", f"{given!r} is not a version number") from None
    if version < 1:
        raise OrderRefused("recipe_version", f"{version}: versions are numbered from 1")
    return name, version


#: Whether an order may be cancelled, by its state: None, or why not (the first words of the refusal).
CANCEL_RULES: dict[str, str | None] = {
    "queued": None,
    "running": "is running: a running lot is stopped or aborted with the PackML commands (Stop, Abort) on the "
    "HMI, the console or the line's PLC, not cancelled",
    "complete": "is complete already",
    "refused": "was refused already",
    "cancelled": "is cancelled already",
}


def cancel_refusal(order: Order) -> str | None:
    """Why ``order`` may not be cancelled (one line), or None when it may (:data:`CANCEL_RULES`)."""
    why = CANCEL_RULES[order.state]
    return None if why is None else f"order {order.order_id} (lot {order.lot_id}) {why}"


def running_lot(local_trace: Path, cell_id: str) -> Order | None:
    """The order a previous service left running (read before anything opens the trace for writing), or None."""
    from cell.trace.engine import make_engine, parse_target

    if not Path(local_trace).is_file():
        return None
    engine = make_engine(parse_target(local_trace), readonly=True)
    try:
        with engine.connect() as conn, conn.begin():
            if not sa.inspect(conn).has_table("orders"):
                return None
            t = orders_table
            row = (
                conn.execute(sa.select(t).where(t.c.cell_id == cell_id, t.c.state == "running"))
                .mappings()
                .first()
            )
    finally:
        engine.dispose()
    return Order(**{k: v for k, v in row.items() if k != "cell_id"}) if row is not None else None


@dataclass(frozen=True)
class OrderOutcome:
    """What a PLC's Start made of its staged order: the order queued, or why it was refused."""

    order: Order | None
    refusal: OrderRefused | None

    @property
    def text(self) -> str:
        if self.order is not None:
            o = self.order
            return f"order {o.order_id} queued: lot {o.lot_id}, {o.recipe} x {o.quantity}"
        return f"refused: {self.refusal}"


class OrderBook:
    """The orders of one cell in its trace file (migrated to the current schema by the trace writer that opened it)."""

    def __init__(self, local_trace: Path, cell_id: str) -> None:
        from cell.trace.engine import make_engine, parse_target

        self.cell_id = cell_id
        self._engine = make_engine(parse_target(local_trace))
        self._conn = self._engine.connect()

    def close(self) -> None:
        self._conn.close()
        self._engine.dispose()

    def _rows(self, where=None, *, order_by=None, limit: int | None = None) -> list[Order]:
        t = orders_table
        q = sa.select(t).where(t.c.cell_id == self.cell_id)
        if where is not None:
            q = q.where(where)
        q = q.order_by(order_by if order_by is not None else t.c.order_id)
        if limit is not None:
            q = q.limit(limit)
        with self._conn.begin():
            rows = self._conn.execute(q).mappings().all()
        return [Order(**{k: v for k, v in r.items() if k != "cell_id"}) for r in rows]

    def get(self, order_id: int) -> Order:
        found = self._rows(orders_table.c.order_id == order_id)
        if not found:
            raise KeyError(order_id)
        return found[0]

    def has_lot(self, lot_id: str) -> bool:
        return bool(self._rows(orders_table.c.lot_id == lot_id))

    def open_orders(self) -> list[Order]:
        """Running first, then the queue in the order it will be started."""
        rows = self._rows(orders_table.c.state.in_(OPEN_STATES))
        return sorted(rows, key=lambda o: (o.state != "running", o.order_id))

    def queued(self) -> list[Order]:
        return [o for o in self.open_orders() if o.state == "queued"]

    def running(self) -> Order | None:
        return next((o for o in self.open_orders() if o.state == "running"), None)

    def recent(self, n: int = 20) -> list[Order]:
        """The last ``n`` orders that ended (complete, refused, cancelled), newest first."""
        t = orders_table
        return self._rows(~t.c.state.in_(OPEN_STATES), order_by=t.c.order_id.desc(), limit=n)

    def add(self, req: OrderRequest) -> Order:
        t = orders_table
        with self._conn.begin():
            top = self._conn.execute(
                sa.select(sa.func.max(t.c.order_id)).where(t.c.cell_id == self.cell_id)
            ).scalar()
            order_id = (top or 0) + 1
            self._conn.execute(
                sa.insert(t).values(
                    cell_id=self.cell_id,
                    order_id=order_id,
                    lot_id=req.lot_id,
                    recipe=req.recipe,
                    quantity=req.quantity,
                    due_t=req.due_t,
                    note=req.note,
                    recipe_version=req.recipe_version,
                    source=req.source,
                    state="queued",
                    t_created=time.time(),
                )
            )
        log.info(
            "order.queued",
            order=order_id,
            lot=req.lot_id,
            recipe=req.recipe,
            version=req.recipe_version,
            source=req.source,
        )
        return self.get(order_id)

    def move_fields(self, order_id: int, **fields) -> None:
        """Record an order's times (``changeover_s``, ...) without changing its state."""
        t = orders_table
        with self._conn.begin():
            self._conn.execute(
                sa.update(t).where(t.c.cell_id == self.cell_id, t.c.order_id == order_id).values(**fields)
            )

    def move(self, order_id: int, state: str, *, reason: str | None = None, **fields) -> Order:
        """Move an order to ``state`` (as :data:`ORDER_STATES` allows), with its times or a reason."""
        old = self.get(order_id)
        if state not in ORDER_STATES[old.state]:
            raise ValueError(f"order {order_id} is {old.state}: it cannot become {state}")
        values = dict(state=state, **fields)
        if reason is not None:
            values["reason"] = reason
        if state in ("complete", "refused", "cancelled") and "t_ended" not in values:
            values["t_ended"] = time.time()
        t = orders_table
        with self._conn.begin():
            self._conn.execute(
                sa.update(t).where(t.c.cell_id == self.cell_id, t.c.order_id == order_id).values(**values)
            )
        log.info("order.moved", order=order_id, lot=old.lot_id, state=state, reason=reason)
        return self.get(order_id)
