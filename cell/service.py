"""`cell serve`: one long-running controller for one cell, taking its lots from the order book.

The runner, the PackML unit, the interlock monitor and the servers (HMI, OPC UA, Modbus, MQTT) are those of
``cell run``, started once and kept across lots. Between lots the unit goes Complete -> Resetting -> Idle, and
in Idle the runner's ``at_idle`` hook (this module's :meth:`CellService.at_idle`) loads the next queued order
(its recipe, plan and model; a changeover to another recipe first asks for a pallet exchange where the pallet
layout differs or the pallet is not empty) and sends Start. After a (re)start nothing moves before the
operator's Reset; a restart finds the order it was running in the book and resumes its lot after that Reset.

What the service does at each point is :data:`IDLE_RULES`, a table you can print.
"""

from __future__ import annotations

import asyncio
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import structlog

from cell.core.packml import Command, CommandRefused, State
from cell.errors import InputError
from cell.orders import (
    MAX_NOTE_CHARS,
    Order,
    OrderBook,
    OrderRefused,
    OrderRequest,
    cancel_refusal,
    check_request,
)
from cell.recipe_offer import Offer, RecipeOffer

log = structlog.get_logger("cell.service")

#: What the service does when the unit rests in Idle, first matching row wins.
IDLE_RULES: tuple[tuple[str, str], ...] = (
    ("a changeover waits for the operator's pallet exchange", "wait (alarm CHANGEOVER_PALLET shown)"),
    (
        "an order's lot was interrupted by a restart",
        "Start: the lot resumes (the operator's Reset came first)",
    ),
    ("an order's lot was stopped or aborted", "wait for the operator's Start (it resumes the lot)"),
    ("an order is queued", "load it (recipe, plan, model; changeover), then Start"),
    ("nothing is queued", "wait"),
)


@dataclass(frozen=True)
class LotRecipe:
    """What a lot of one recipe runs with on this cell (loaded once per recipe)."""

    plan: object  # cell.plan.RecipePlan
    vision: object  # cell.vision_stack.VisionStack
    model_version: str | None


@dataclass(frozen=True)
class Changeover:
    """Why the next lot needs the operator before it starts (empty: it does not)."""

    from_recipe: str | None
    to_recipe: str
    pallet_exchange: str | None  # why a pallet exchange is needed, or None

    @property
    def needed(self) -> bool:
        return self.from_recipe is not None and self.from_recipe != self.to_recipe


def plan_changeover(
    from_recipe: str | None,
    to_recipe: str,
    *,
    layout_from,
    layout_to,
    pallet_parts: int,
    pallet_uncertain: int,
) -> Changeover:
    """The changeover decision: a lot of another recipe on a pallet of another layout (rows, cols, pitch), or
    on a pallet that is not empty, needs a pallet exchange first. Same recipe: the lot goes on where the last
    one left the pallet."""
    if from_recipe is None or from_recipe == to_recipe:
        return Changeover(from_recipe, to_recipe, None)
    why = None
    if layout_from != layout_to and (pallet_parts or pallet_uncertain):
        why = f"the pallet layout of {to_recipe} differs from {from_recipe}'s and the pallet holds parts"
    elif pallet_parts or pallet_uncertain:
        why = f"the pallet holds {pallet_parts} parts of {from_recipe}"
    return Changeover(from_recipe, to_recipe, why)


def speed_for(
    ppm: float, *, recipe_speed_pct: int, ideal_cycle_s: float | None
) -> tuple[int | None, str | None]:
    """The robot speed (percent) for the line's MachSpeed ``ppm``, or why it is refused. The recipe's
    ``speed_pct`` is its qualified top speed, reached at the nameplate rate 60 / ``ideal_cycle_s``; the line may
    slow the cell down in proportion, never speed it past the recipe."""
    if ideal_cycle_s is None:
        return None, "no nameplate cycle (hmi.ideal_cycle_s) to convert parts/min into a robot speed"
    nominal_ppm = 60.0 / ideal_cycle_s
    if ppm <= 0:
        return None, "MachSpeed 0: stop the cell with Stop or Hold, not with its speed"
    if ppm > nominal_ppm + 1e-9:
        return None, f"{ppm:g} parts/min is above the recipe's {nominal_ppm:g} parts/min"
    return max(1, round(recipe_speed_pct * ppm / nominal_ppm)), None


def _layout(plan) -> tuple:
    return (plan.pallet_rows, plan.pallet_cols, plan.pallet_pitch_x_mm, plan.pallet_pitch_y_mm)


@dataclass
class OrderDesk:
    """The order book as the sources see it (in the runner's loop): submit, cancel, list, the recipes offered."""

    book: OrderBook
    # what an order may name now: a cell.recipe_offer.Offer, or a callable giving it (RecipeOffer.current: the
    # recipe files and the approved versions as they are when asked)
    offer: object
    lot_exists: object  # callable lot_id -> bool (the trace's lots)
    on_change: list = field(default_factory=list)

    def current_offer(self) -> Offer:
        return self.offer() if callable(self.offer) else self.offer

    @property
    def recipes(self) -> tuple[str, ...]:
        return self.current_offer().recipes

    def submit(self, raw: dict, source: str, offer: Offer | None = None) -> Order:
        """Queue an order (raises :class:`OrderRefused` naming the field). ``offer``: :meth:`current_offer` as a
        web server's thread read it (else read here)."""
        offer = offer if offer is not None else self.current_offer()
        req: OrderRequest = check_request(
            raw,
            source,
            recipes=offer.recipes,
            lots_taken=lambda lot: self.book.has_lot(lot) or self.lot_exists(lot),
            approved=offer.approved,
            unavailable=offer.unavailable,
        )
        order = self.book.add(req)
        self._changed()
        return order

    def cancel(self, order_id: int, who: str, reason: str) -> Order:
        """Cancel a queued order, with who and why (raises :class:`OrderRefused`: ``order_id`` unknown,
        ``state`` not queued (:func:`cell.orders.cancel_refusal`), ``reason`` missing)."""
        try:
            order = self.book.get(order_id)
        except KeyError:
            raise OrderRefused("order_id", f"no order {order_id} on this cell") from None
        refusal = cancel_refusal(order)
        if refusal is not None:
            raise OrderRefused("state", refusal)
        why = " ".join(str(reason or "").split())
        if not why:
            raise OrderRefused("reason", "say why the order is cancelled")
        if len(why) > MAX_NOTE_CHARS:
            raise OrderRefused("reason", f"longer than {MAX_NOTE_CHARS} characters")
        order = self.book.move(order_id, "cancelled", reason=why, cancelled_by=who)
        log.info("service.order_cancelled", order=order_id, lot=order.lot_id, by=who, reason=why)
        self._changed()
        return order

    def _changed(self) -> None:
        for fn in self.on_change:
            fn()

    def listing(self, offer: Offer | None = None) -> dict:
        """The running order, the queue and the last orders (the book's), and what is offered (``offer`` as a web
        server's thread read it, else read here)."""
        offer = offer if offer is not None else self.current_offer()
        return {
            "running": _d(self.book.running()),
            "queue": [o.to_dict() for o in self.book.queued()],
            "recent": [o.to_dict() for o in self.book.recent(10)],
            "recipes": list(offer.recipes),
            "require_approved": offer.approved is not None,
            "offered": offer.offered(),
            "unavailable": dict(offer.unavailable),
        }


def _d(o: Order | None) -> dict | None:
    return o.to_dict() if o is not None else None


class CellService:
    """The hook and the bookkeeping between the runner and the order book (in the runner's loop)."""

    def __init__(
        self,
        session,
        book: OrderBook,
        *,
        cfg_path: Path,
        offer,
        resumed: Order | None,
        book_path: Path,
    ):
        self.session = session
        self.cfg = session.cfg
        self.cfg_path = cfg_path
        self.book = book
        self.calibration = None
        self.book_path = Path(book_path)  # the local trace file: the book, the recipe versions
        standby = LotRecipe(session.plan, session.controller.vision, session.controller.model_version)
        # by (recipe, version): the standby or resumed lot's is loaded already
        self._recipes: dict[tuple[str, int | None], LotRecipe] = {
            (session.recipe.name, resumed.recipe_version if resumed is not None else None): standby
        }
        self._loaded = standby  # what the controller runs now
        self.current: Order | None = resumed
        self._resume_on_idle = resumed is not None
        self._changeover: tuple[Order, float, int] | None = (
            None  # (order, t0, pallet id) waiting for a pallet
        )
        self.hub = None  # set once the servers run: its lifetime counts follow the lot
        self.desk = OrderDesk(book, offer, self._lot_exists)
        self.lots_done: list[str] = []
        c = session.controller
        c.at_idle = self.at_idle
        c.machine.add_listener(self._on_state)

    def _lot_exists(self, lot: str) -> bool:
        return any(x.lot_id == lot for x in self.session.trace.lots())

    # ------------------------------------------------------------------ the runner's hooks
    def _on_state(self, _old: State, new: State, _t: float, _duration_s: float) -> None:
        c = self.session.controller
        if new == State.COMPLETE and self.current is not None:
            order = self.book.move(self.current.order_id, "complete")
            self.lots_done.append(order.lot_id)
            log.info("service.lot_complete", order=order.order_id, lot=order.lot_id)
            self.current = None
            # the next lot starts from Idle: Complete -> Resetting -> Idle
            c.send(Command.RESET, source="service").add_done_callback(
                lambda f: f.cancelled() or f.exception()
            )

    async def at_idle(self, c) -> None:
        """The unit rests in Idle with no command queued: :data:`IDLE_RULES`."""
        if self._changeover is not None:
            order, t0, pallet_id = self._changeover
            if c.pallet.pallet_id == pallet_id:
                return  # the operator has not exchanged the pallet yet
            self._changeover = None
            c.alarm_book.clear()
            self._start(c, order, changeover_s=time.time() - t0)
            return
        if self.current is not None:
            if self._resume_on_idle:
                self._resume_on_idle = False
                self._send(c, Command.START)
            return
        queued = self.book.queued()
        if not queued:
            return
        order = queued[0]
        t0 = time.time()
        previous = c.recipe_name  # what the cell is set up for: the last lot's, or the standby lot's
        try:
            lot = await self._lot_recipe(order.recipe, order.recipe_version)
        except (InputError, OSError, ValueError) as exc:
            if self.book.get(order.order_id).state == "queued":
                self.book.move(order.order_id, "refused", reason=f"recipe {order.recipe_label}: {exc}")
            self._changed()
            return
        if self.book.get(order.order_id).state != "queued":
            return  # cancelled while its recipe loaded: the next one is looked at in Idle again
        old_plan = self._loaded
        co = plan_changeover(
            previous,
            order.recipe,
            layout_from=_layout(old_plan.plan) if old_plan else None,
            layout_to=_layout(lot.plan),
            pallet_parts=len(c.pallet.occupied),
            pallet_uncertain=len(c.pallet.uncertain),
        )
        self._load(c, order, lot)
        self.book.move(order.order_id, "running", t_started=time.time())
        self.current = self.book.get(order.order_id)
        if co.needed:
            await self._change_washers(c, order, old_plan.plan if old_plan else None, lot)
        if co.pallet_exchange is not None:
            self._changeover = (order, t0, c.pallet.pallet_id)
            c.alarm_book.alarm(
                "CHANGEOVER_PALLET",
                "warning",
                f"changeover to {order.recipe}: {co.pallet_exchange}; exchange the pallet",
            )
            if c.operator is not None and c.operator.exchange_pallet():  # the simulated operator does it
                c.actions.action("pallet", source="sim-operator")
            return
        self._start(c, self.current, changeover_s=time.time() - t0 if co.needed else None)

    async def _change_washers(self, c, order: Order, old_plan, lot: LotRecipe) -> None:
        """The feeder emptied for the new size: the washers on the surface counted by the feeder camera, then
        purged with the old recipe's purge motion; the hopper's washers are the operator's to change (the
        simulated operator changes them in the twin). Traced as the operator action ``changeover``."""
        from cell.core.strategy import Action

        counted = None
        try:
            view = await c.look._grab_and_see()
            counted = view.counts.total
            if old_plan is not None:
                reps, speed = next((r, sp) for a, r, sp in old_plan.motions if a is Action.PURGE)
                await c.devices.feeder.run(Action.PURGE.feeder_action, reps, speed)
        except Exception as exc:  # noqa: BLE001 - a device fault: the order goes on, the alarm says so
            c.alarm_book.alarm(
                "CHANGEOVER_PURGE_FAILED", "warning", f"changeover to {order.recipe}: purge failed: {exc}"
            )
        swapped = None
        if c.operator is not None and hasattr(c.operator, "change_washers"):
            try:
                swapped = c.operator.change_washers(lot.plan, self.cfg.simulation.hopper_parts)
            except (AttributeError, ValueError) as exc:  # a served twin's proxy has no changeover
                log.warning("service.sim_changeover_failed", error=str(exc))
        detail = {
            "from": c.recipe_name if old_plan is None else old_plan.recipe_name,
            "to": order.recipe,
            "purged_counted": counted,
            "order": order.order_id,
        }
        if swapped is not None:
            detail["sim_washers_out"] = swapped
        c.trace.operator_action("changeover", detail, source="service", lot_id=None)
        log.info("service.changeover_purge", **detail)

    def apply_speed(self, ppm: float, source: str) -> str | None:
        """The line's MachSpeed: the robot speed at the next safe point, or why not (:func:`speed_for`)."""
        c = self.session.controller
        recipe_pct = self._loaded.plan.speed_pct
        pct, reason = speed_for(ppm, recipe_speed_pct=recipe_pct, ideal_cycle_s=self.cfg.hmi.ideal_cycle_s)
        if reason is not None:
            log.warning("service.mach_speed_refused", ppm=ppm, source=source, reason=reason)
            return reason
        c.set_speed(pct, source=source)
        return None

    def _last_recipe(self) -> str | None:
        done = self.book.recent(1)
        return done[0].recipe if done else None

    def _load(self, c, order: Order, lot: LotRecipe) -> None:
        from cell.assemble import run_settings

        settings = run_settings(lot.plan, order.lot_id, order.quantity)
        settings = type(settings)(**{**settings.__dict__, "lookahead": c.settings.lookahead})
        c.begin_lot(
            settings,
            vision=lot.vision,
            strategy=lot.plan.feeder_strategy(),
            recipe_name=lot.plan.recipe_name,
            recipe_digest=lot.plan.recipe_digest,
            model_version=lot.model_version,
        )
        self.session.lot_id, self.session.plan = order.lot_id, lot.plan
        self._loaded = lot
        if self.hub is not None:
            self.hub.acc_base = c.trace.part_counts(exclude_lot=order.lot_id)

    def _start(self, c, order: Order, *, changeover_s: float | None) -> None:
        if changeover_s is not None:
            self.book.move_fields(order.order_id, changeover_s=changeover_s)
            log.info("service.changeover", order=order.order_id, seconds=round(changeover_s, 3))
        self.current = self.book.get(order.order_id)
        self._send(c, Command.START)
        self._changed()

    def _send(self, c, cmd: Command) -> None:
        def done(f: asyncio.Future) -> None:
            if not f.cancelled() and isinstance(f.exception(), CommandRefused):
                log.warning("service.command_refused", command=cmd.label, reason=f.exception().reason)

        c.send(cmd, source="service").add_done_callback(done)

    def _changed(self) -> None:
        for fn in self.desk.on_change:
            fn()

    async def _lot_recipe(self, name: str, version: int | None = None) -> LotRecipe:
        """The plan, vision stack and model of recipe ``name`` (its approved ``version``, or its file) on this
        cell (loaded off the runner's loop)."""
        if (name, version) in self._recipes:
            return self._recipes[(name, version)]
        lot = await asyncio.to_thread(self._build_lot_recipe, name, version)
        self._recipes[(name, version)] = lot
        return lot

    def _build_lot_recipe(self, name: str, version: int | None) -> LotRecipe:
        from cell.assemble import load_calibration
        from cell.model_store import obtain_model
        from cell.plan import plan_for_cell
        from cell.recipe import load_recipe
        from cell.vision_stack import VisionStack

        calibration = load_calibration(self.cfg, self.cfg_path)
        release = None if version is None else stored_version(self.book_path, self.cfg.name, name, version)
        recipe = load_recipe(name) if release is None else release.recipe()
        plan = plan_for_cell(recipe, self.cfg, calibration)
        model, model_version = obtain_model(self.cfg, self.cfg_path, plan, calibration, release=release)
        return LotRecipe(plan, VisionStack(plan, model, calibration), model_version)


__all__ = ["IDLE_RULES", "CellService", "Changeover", "OrderDesk", "OrderRefused", "plan_changeover"]


def open_service(
    cfg, cfg_path: Path, where, *, recipe_name: str, time_scale=None, seed=None, hopper_parts=None
):
    """After the hold and the restart checks: the session (the order the last service left running, resumed, or
    a standby lot that stays unopened until an order or a found washer needs it) and its service."""
    from cell.orders import running_lot
    from cell.recipe import load_recipe
    from cell.session import open_session

    resumed = running_lot(where.local_path, cfg.name)
    known = set()
    if where.exists():
        with where.open() as db:
            known = {x.lot_id: x.end_state for x in db.lots()}
    resume = resumed is not None and resumed.lot_id in known
    lot = resumed.lot_id if resumed is not None else time.strftime("STANDBY-%Y%m%d-%H%M%S")
    release = None
    if resumed is not None and resumed.recipe_version is not None:  # the approved version it was running
        release = stored_version(where.local_path, cfg.name, resumed.recipe, resumed.recipe_version)
        recipe = release.recipe()
    else:
        recipe = load_recipe(resumed.recipe if resumed is not None else recipe_name)
    session = open_session(
        cfg,
        cfg_path,
        recipe,
        db_path=where.db,
        lot_id=lot,
        parts=resumed.quantity if resumed is not None else 1,
        seed=seed,
        hopper_parts=hopper_parts,
        time_scale=time_scale,
        resume=resume,
        release=release,
    )
    book = OrderBook(where.local_path, cfg.name)
    service = CellService(
        session,
        book,
        cfg_path=cfg_path,
        offer=RecipeOffer(cfg, cfg_path, where.local_path).current,
        resumed=resumed,
        book_path=where.local_path,
    )
    return session, service


def stored_version(local_trace: Path, cell_id: str, name: str, version: int):
    """Approved version ``version`` of ``name`` from the cell's trace (a :class:`cell.recipe_release.RecipeVersion`:
    its ``recipe()`` is what an order of ``NAME@VERSION`` runs, whatever the recipe file says today, with the model
    its approval pinned); :class:`InputError` if it is not approved."""
    from cell.recipe_release import approved_versions
    from cell.trace import open_reader

    with open_reader(local_trace, cell_id) as db:
        found = next((v for v in approved_versions(db, name) if v.version == version), None)
    if found is None:
        raise InputError(str(local_trace), f"recipe {name}@{version} is not an approved version in the trace")
    return found


async def serve(session, service: CellService, stopper, listen, *, console: bool = False) -> State:
    """Run the servers and the runner until a signal's Stop path has ended (or ``shutdown()``). ``console``:
    the operator's words of ``cell run`` read from stdin (reset, start, stop, pallet, ..., quit)."""
    from cell.packtags.plc_orders import PlcOrders
    from cell.servers import operator_servers

    c = session.controller
    async with operator_servers(session, listen, orders=service.desk) as served:
        service.urls = served.urls
        for name, url in served.urls.items():
            print(f"serving {name}: {url}", file=sys.stderr, flush=True)
        if console:
            _console(c)
        service.hub = served.hub
        served.hub.apply_speed = service.apply_speed
        served.hub.plc_orders = PlcOrders(service.desk, session.cfg.plc_orders.products, c.alarm_book)
        service.desk.on_change.append(served.hub.changed)
        for name, url in served.urls.items():
            log.info("service.serving", server=name, url=url)
        if stopper is not None:  # signals: the main thread's loop only (`cell serve`)
            stopper.install(asyncio.get_running_loop())
        return await session.run(exit_states=frozenset(), autostart=False)


def _console(controller) -> None:
    """Read the operator's console words from stdin in a thread; each is performed in the runner's loop."""
    from cell.ports.console import console_word

    loop = asyncio.get_running_loop()

    def perform(line: str) -> None:
        reply = console_word(controller, line)
        if reply:
            print(reply, file=sys.stderr, flush=True)

    def read() -> None:
        for line in sys.stdin:
            loop.call_soon_threadsafe(perform, line)

    threading.Thread(target=read, name="operator-console", daemon=True).start()
