"""`cell serve`: production orders (the checks, the book in the trace file), the changeover decision, and a served
cell that runs lot after lot from orders given over its MES API, the twin agreeing with the trace after each."""

from __future__ import annotations

import base64
import json
import os
import subprocess
import sys
import time
import urllib.error
import urllib.request

import pytest
import sqlalchemy as sa
from served_service import REPO, approve_recipe, check_changeover, served_service
from test_restart import assert_twin_equals_db

from cell.cli import main
from cell.core.packml import Command, State
from cell.orders import OrderBook, OrderRefused, check_request
from cell.servers import Listen
from cell.service import IDLE_RULES, plan_changeover
from cell.trace import TraceDB

RECIPES = ("ka-20", "ka-26")


def _check(raw: dict, taken=()):
    return check_request(raw, "test", recipes=RECIPES, lots_taken=lambda lot: lot in taken)


@pytest.mark.parametrize(
    "raw, field",
    [
        ({"lot_id": "", "recipe": "ka-20", "quantity": 5}, "lot_id"),
        ({"lot_id": "A B", "recipe": "ka-20", "quantity": 5}, "lot_id"),
        ({"lot_id": "L1", "recipe": "ka-20", "quantity": 5}, "lot_id"),  # taken
        ({"lot_id": "L2", "recipe": "ka-99", "quantity": 5}, "recipe"),
        ({"lot_id": "L2", "recipe": "ka-20", "quantity": "five"}, "quantity"),
        ({"lot_id": "L2", "recipe": "ka-20", "quantity": 0}, "quantity"),
        ({"lot_id": "L2", "recipe": "ka-20", "quantity": 5, "due_t": "soon"}, "due_t"),
    ],
)
def test_a_bad_order_is_refused_naming_the_field(raw, field):
    with pytest.raises(OrderRefused) as exc:
        _check(raw, taken=("L1",))
    assert exc.value.field == field and str(exc.value).startswith(f"{field}: ")


def test_the_order_book_keeps_the_queue_in_the_trace_file(tmp_path):
    db = tmp_path / "cell.db"
    TraceDB(db, cell_id="c").close()  # a new trace file is made at the schema with the orders table
    book = OrderBook(db, "c")
    a = book.add(_check({"lot_id": "A", "recipe": "ka-20", "quantity": 3}))
    b = book.add(_check({"lot_id": "B", "recipe": "ka-26", "quantity": 4, "note": "rush"}))
    assert [o.lot_id for o in book.queued()] == ["A", "B"] and book.has_lot("B")
    book.move(a.order_id, "running", t_started=1.0)
    with pytest.raises(ValueError, match="cannot become queued"):
        book.move(a.order_id, "queued")
    assert book.running().lot_id == "A" and [o.lot_id for o in book.open_orders()] == ["A", "B"]
    book.move(a.order_id, "complete")
    assert [o.lot_id for o in book.recent()] == ["A"] and book.get(b.order_id).note == "rush"
    book.close()


def test_where_the_cell_takes_approved_versions_only_an_order_names_one():
    approved = {"ka-20": (1, 3), "ka-26": ()}

    def check(recipe, **extra):
        raw = {"lot_id": "L", "recipe": recipe, "quantity": 2, **extra}
        return check_request(raw, "t", recipes=RECIPES, lots_taken=lambda lot: False, approved=approved)

    assert check("ka-20").recipe_version == 3  # the newest approved version
    assert check("ka-20@1").recipe_version == check("ka-20", recipe_version=1).recipe_version == 1
    for recipe, extra, field, words in [
        ("ka-26", {}, "recipe", "recipe: ka-26 has no approved version on this cell: an engineer qualifies"),
        (
            "ka-20@2",
            {},
            "recipe_version",
            "recipe_version: ka-20@2 is not approved (approved: ka-20@1, ka-20@3)",
        ),
        ("ka-20@two", {}, "recipe_version", "recipe_version: 'two' is not a version number"),
        ("ka-20", {"recipe_version": 0}, "recipe_version", "versions are numbered from 1"),
    ]:
        with pytest.raises(OrderRefused) as exc:
            check(recipe, **extra)
        assert exc.value.field == field and words in str(exc.value) and "\n" not in str(exc.value)
    # a cell that runs its recipe files (the simulated cell): a version is refused, the name is taken
    assert _check({"lot_id": "L", "recipe": "ka-26", "quantity": 1}).recipe_version is None
    with pytest.raises(OrderRefused, match="orders.require_approved: false"):
        _check({"lot_id": "L", "recipe": "ka-26@1", "quantity": 1})


def test_a_real_cell_takes_approved_versions_only_unless_its_config_says_otherwise():
    from cell.config import OrdersSection, load_config

    assert OrdersSection().require_approved  # the default: the safe side
    assert load_config("lab-example")[0].orders.require_approved
    assert load_config("sim-wire")[0].orders.require_approved
    assert not load_config("sim")[0].orders.require_approved  # the simulated cell runs its recipe files


def test_a_queued_order_is_cancelled_with_who_when_and_why_a_running_one_is_not(tmp_path):
    import time

    from cell.auth import RIGHTS, User, format_rights
    from cell.recipe_offer import Offer
    from cell.service import OrderDesk

    db = tmp_path / "cell.db"
    TraceDB(db, cell_id="c").close()
    book = OrderBook(db, "c")
    changes = []
    desk = OrderDesk(book, Offer(RECIPES), lambda lot: False, on_change=[lambda: changes.append(1)])
    a = desk.submit({"lot_id": "A", "recipe": "ka-20", "quantity": 3}, "mes:op")
    b = desk.submit({"lot_id": "B", "recipe": "ka-20", "quantity": 3}, "mes:op")
    book.move(a.order_id, "running", t_started=1.0)
    for order_id, reason, field, words in [
        (a.order_id, "late", "state", "order 1 (lot A) is running: a running lot is stopped or aborted with the "
         "PackML commands (Stop, Abort)"),
        (b.order_id, "  ", "reason", "reason: say why the order is cancelled"),
        (99, "late", "order_id", "order_id: no order 99 on this cell"),
    ]:  # fmt: skip
        with pytest.raises(OrderRefused) as exc:
            desk.cancel(order_id, "hmi:anna", reason)
        assert exc.value.field == field and words in str(exc.value)
    assert book.get(a.order_id).state == "running" and book.get(b.order_id).state == "queued"
    t0 = time.time()
    cancelled = desk.cancel(b.order_id, "hmi:anna", " the customer\n withdrew it ")
    assert (cancelled.state, cancelled.cancelled_by, cancelled.reason) == (
        "cancelled",
        "hmi:anna",
        "the customer withdrew it",
    )
    assert cancelled.t_ended >= t0 and len(changes) == 3  # two orders queued, one cancelled
    with pytest.raises(OrderRefused, match="is cancelled already"):
        desk.cancel(b.order_id, "hmi:anna", "again")
    book.close()
    again = OrderBook(db, "c")  # kept in the trace file
    assert again.get(b.order_id).cancelled_by == "hmi:anna" and again.queued() == []
    again.close()
    # who may: the one table of rights, printed as it is
    assert [r for r in RIGHTS if User("x", r).may_order] == ["operator"]
    assert "order    operator   queue and cancel production orders" in format_rights()
    assert not User("v", "viewer").may_order and not User("e", "engineer").may_order


def test_a_schema_7_trace_gets_the_version_and_the_canceller_of_its_orders(tmp_path):
    from cell.trace.engine import make_engine, parse_target, upgrade

    path = tmp_path / "old.db"
    engine = make_engine(parse_target(path))
    with engine.connect() as conn, conn.begin():
        upgrade(conn, cell_id="c", target="0007")
        for column in ("recipe_version", "cancelled_by"):  # as schema 7 made them: 0007 reads today's model
            conn.execute(sa.text(f"ALTER TABLE orders DROP COLUMN {column}"))
        conn.execute(sa.text(
            "INSERT INTO orders (cell_id, order_id, lot_id, recipe, quantity, note, source, state, t_created) "
            "VALUES ('c', 1, 'OLD', 'ka-20', 5, '', 'cli', 'queued', 1.0)"))  # fmt: skip
    engine.dispose()
    TraceDB(path, cell_id="c").close()  # the cell's own file: migrated when opened for writing
    book = OrderBook(path, "c")
    (old,) = book.queued()
    assert (old.lot_id, old.recipe_version, old.cancelled_by, old.recipe_label) == (
        "OLD",
        None,
        None,
        "ka-20",
    )
    book.close()


def test_a_changeover_asks_for_a_pallet_exchange_only_where_needed():
    lay20, lay26 = (5, 8, 25.0, 25.0), (5, 8, 32.0, 32.0)
    same = plan_changeover(
        "ka-20", "ka-20", layout_from=lay20, layout_to=lay20, pallet_parts=7, pallet_uncertain=0
    )
    assert not same.needed and same.pallet_exchange is None
    empty = plan_changeover(
        "ka-20", "ka-26", layout_from=lay20, layout_to=lay26, pallet_parts=0, pallet_uncertain=0
    )
    assert empty.needed and empty.pallet_exchange is None
    part = plan_changeover(
        "ka-20", "ka-26", layout_from=lay20, layout_to=lay26, pallet_parts=3, pallet_uncertain=0
    )
    assert "layout" in part.pallet_exchange
    assert len(IDLE_RULES) == 5


def _api(url: str, body=None, *, user="operator", password="operator", method=None):
    req = urllib.request.Request(url, data=None if body is None else json.dumps(body).encode(), method=method)
    req.add_header("Authorization", "Basic " + base64.b64encode(f"{user}:{password}".encode()).decode())
    req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


@pytest.mark.slow  # two lots through the in-process cell: a few seconds
def test_two_orders_from_the_mes_api_run_one_after_the_other(tmp_path):
    quick = {"model": {"train_synthetic_images": 6}}  # the service is under test, not the classifier
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=quick) as (cell, service):
        base = cell.urls["hmi"]
        c = cell.controller
        schema = json.loads(urllib.request.urlopen(base + "api/openapi.json", timeout=10).read())
        post = schema["paths"]["/api/orders"]["post"]
        assert post["operationId"] == "createOrder"
        recipe = "ka-real"  # the standby lot's recipe: its model is loaded already
        assert recipe in schema["components"]["schemas"]["OrderIn"]["properties"]["recipe"]["enum"]
        assert _api(base + "api/orders", {"lot_id": "A", "recipe": recipe, "quantity": 6})[0] == 201
        assert (
            _api(base + "api/orders", {"lot_id": "A", "recipe": recipe, "quantity": 6})[1]["field"]
            == "lot_id"
        )
        assert (
            _api(base + "api/orders", {"lot_id": "X", "recipe": recipe, "quantity": 1}, password="no")[0]
            == 401
        )
        assert _api(base + "api/orders", {"lot_id": "X", "recipe": recipe, "quantity": 1}, user="viewer",
                    password="viewer")[0] == 403  # fmt: skip
        assert (
            _api(base + "api/orders", {"lot_id": "B", "recipe": recipe, "quantity": 4, "note": "n"})[0] == 201
        )
        # nothing moves before the operator's Reset
        assert c.state == State.STOPPED and c.stats.parts_done == 0
        cell.call(lambda: c.send(Command.RESET, source="test"))
        cell.wait_for(lambda: len(service.lots_done) == 1, 60, "lot A complete")
        cell.wait_for(lambda: c.state == State.EXECUTE and c.settings.lot_id == "B", 20, "lot B under way")
        # twin == DB once lot B has begun, at rest: Held, and the writes queued so far committed. While a motion
        # is in flight the simulated arm may have released a washer whose settle the runner has not yet written.
        cell.call(lambda: c.send(Command.HOLD, source="test"))
        cell.wait_state(State.HELD)
        cell.call(
            lambda: (c.trace.flush(), assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db"))
        )
        cell.call(lambda: c.send(Command.UNHOLD, source="test"))
        cell.wait_for(lambda: len(service.lots_done) == 2, 60, "lot B complete")
        cell.wait_state(State.IDLE)
        status, listing = _api(base + "api/orders")
        assert status == 200 and [o["state"] for o in listing["recent"]] == ["complete", "complete"]
        assert {o["source"] for o in listing["recent"]} == {"mes:operator"}
        health = json.loads(urllib.request.urlopen(base + "health", timeout=10).read())
        assert health == {"ok": True, "state": "Idle", "lot_id": "B"}
        cell.call(lambda: c.trace.flush())
        assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db")
    with TraceDB(tmp_path / "cell.db", readonly=True) as db:
        lots = {x.lot_id: x for x in db.lots()}
        assert lots["A"].end_state == lots["B"].end_state == "complete"
        assert lots["B"].target_parts == 4
        assert sum(1 for p in db.parts("A") if p.status == "done") == 6
        assert sum(1 for p in db.parts("B") if p.status == "done") == 4


def test_mach_speed_is_applied_within_the_recipe_and_refused_otherwise():
    from cell.service import speed_for

    assert speed_for(30.0, recipe_speed_pct=40, ideal_cycle_s=1.0) == (20, None)  # half the nameplate rate
    assert speed_for(60.0, recipe_speed_pct=40, ideal_cycle_s=1.0) == (40, None)
    pct, why = speed_for(90.0, recipe_speed_pct=40, ideal_cycle_s=1.0)
    assert pct is None and "above the recipe's 60 parts/min" in why
    assert "nameplate" in speed_for(30.0, recipe_speed_pct=40, ideal_cycle_s=None)[1]
    assert "Stop or Hold" in speed_for(0.0, recipe_speed_pct=40, ideal_cycle_s=1.0)[1]


@pytest.mark.slow  # two recipes' models and two lots: several seconds
def test_an_mes_orders_ka_20_then_ka_26_from_the_openapi_document_and_the_cell_changes_over(tmp_path):
    """An MES client built from the served OpenAPI document alone (:mod:`mes_client`) orders a ka-20 lot,
    follows it to its end through the API, then orders a ka-26 lot: the cell purges the feeder, asks for the
    pallet exchange (the simulated operator confirms it), and the second lot completes; the twin agrees with
    the trace."""
    from jsonschema.exceptions import ValidationError
    from mes_client import MesClient

    quick = {"model": {"train_synthetic_images": 6}}
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=quick, recipe="ka-20") as (
        cell,
        service,
    ):
        c = cell.controller
        mes = MesClient(cell.urls["hmi"], "operator", "operator")
        assert {"ka-20", "ka-26"} <= set(mes.schema("OrderIn")["properties"]["recipe"]["enum"])
        with pytest.raises(
            ValidationError, match="'ka-99' is not one of"
        ):  # the document's enum, checked here
            mes.call("createOrder", {"lot_id": "M99", "recipe": "ka-99", "quantity": 3})

        def until_complete(lot: str, timeout_s: float = 120.0) -> None:
            """Polled through the API from this thread (the API answers from the cell's loop)."""
            t_end = time.monotonic() + timeout_s
            while time.monotonic() < t_end:
                status, listing = mes.call("listOrders")
                assert status == 200
                if any(o["lot_id"] == lot and o["state"] == "complete" for o in listing["recent"]):
                    return
                time.sleep(0.1)
            raise AssertionError(f"lot {lot} not complete in {timeout_s} s; alarms {c.alarms[-4:]}")

        status, first = mes.call("createOrder", {"lot_id": "M20", "recipe": "ka-20", "quantity": 3})
        assert status == 201 and first["state"] == "queued"
        cell.call(lambda: c.send(Command.RESET, source="console"))  # the operator's Reset at the cell
        until_complete("M20")
        assert service.lots_done == ["M20"]
        status, second = mes.call("createOrder", {"lot_id": "M26", "recipe": "ka-26", "quantity": 3})
        assert status == 201 and second["order_id"] == first["order_id"] + 1
        until_complete("M26")
        cell.wait_state(State.IDLE)
        assert mes.call("health") == (200, {"ok": True, "state": "Idle", "lot_id": "M26"})
        cell.call(lambda: c.trace.flush())
        books = assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db")
        assert books["floor"] == 0
    change = check_changeover(tmp_path / "cell.db", {"M20": "ka-20", "M26": "ka-26"}, 3, "mes:operator")
    assert change["detail"]["order"] == second["order_id"]


def test_cell_lot_cancel_says_when_no_service_answers(monkeypatch, capsys):
    monkeypatch.setenv("CELL_PASSWORD", "operator")
    assert main(["lot", "cancel", "L1", "--url", "http://127.0.0.1:9/", "--reason", "late"]) == 1
    assert "no cell serve answers at http://127.0.0.1:9/" in capsys.readouterr().err


def _cli(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "CELL_PASSWORD": "operator"}
    return subprocess.run(
        [sys.executable, "-m", "cell", "lot", *args, "--user", "operator"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )


@pytest.mark.slow  # a served cell taking approved versions only, its API and `cell lot` three times: seconds
def test_only_approved_versions_are_ordered_and_a_queued_order_is_cancelled_from_the_api_and_the_cli(
    tmp_path, capsys
):
    version = approve_recipe(tmp_path / "cell.db", "sim")  # as an engineer releases it
    sections = {"model": {"train_synthetic_images": 6}, "orders": {"require_approved": True}}
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=sections) as (cell, service):
        base, c = cell.urls["hmi"], cell.controller
        paths = json.loads(urllib.request.urlopen(base + "api/openapi.json", timeout=10).read())["paths"]
        assert paths["/api/orders/{order_id}"]["delete"]["operationId"] == "deleteOrder"
        assert paths["/api/orders/{order_id}/cancel"]["post"]["operationId"] == "cancelOrder"
        # ka-20 compiles for this cell but has no approved version: refused, one line naming it
        status, reply = _api(base + "api/orders", {"lot_id": "X", "recipe": "ka-20", "quantity": 1})
        assert status == 400 and reply["field"] == "recipe"
        assert reply["error"].startswith("recipe: ka-20 has no approved version on this cell")
        status, reply = _api(
            base + "api/orders", {"lot_id": "X", "recipe": f"ka-real@{version + 1}", "quantity": 1}
        )
        assert status == 400 and reply["field"] == "recipe_version"
        status, a = _api(base + "api/orders", {"lot_id": "A", "recipe": "ka-real", "quantity": 30})
        assert status == 201 and a["recipe_label"] == f"ka-real@{version}" and a["recipe_version"] == version
        status, b = _api(base + "api/orders", {"lot_id": "B", "recipe": "ka-real", "quantity": 2})
        assert _api(base + "api/orders")[1]["offered"] == [f"ka-real@{version}"]
        # cancelling: a reason is needed, a viewer may not, an unknown order is 404
        cancel_b = f"{base}api/orders/{b['order_id']}"
        assert _api(cancel_b, method="DELETE")[:2] == (400, {"error": "reason: say why the order is cancelled",
                                                          "field": "reason"})  # fmt: skip
        assert _api(cancel_b + "?reason=no", user="viewer", password="viewer", method="DELETE")[0] == 403
        assert _api(f"{base}api/orders/99/cancel", {"reason": "x"})[0] == 404
        # the Lot page's cancel form takes a logged-in operator's session (and its CSRF token), never Basic
        form = urllib.request.Request(f"{base}orders/{b['order_id']}/cancel", data=b"reason=x", method="POST")
        form.add_header("X-Requested-With", "hmi")
        with pytest.raises(urllib.error.HTTPError) as exc:
            urllib.request.urlopen(form, timeout=10)
        assert exc.value.code == 401 and json.loads(exc.value.read())["message"] == "refused: log in first"
        status, reply = _api(cancel_b + "?reason=material%20short", method="DELETE")
        assert status == 200 and (reply["state"], reply["cancelled_by"], reply["reason"]) == (
            "cancelled", "mes:operator", "material short")  # fmt: skip
        # the command line: an unapproved recipe refused naming --recipe (exit 2); queue C, cancel it
        with pytest.MonkeyPatch.context() as mp:
            mp.setenv("CELL_PASSWORD", "operator")
            start = ["lot", "start", "--url", base, "--user", "operator", "--lot", "X", "--quantity", "1"]
            assert main([*start, "--recipe", "ka-20"]) == 2
            assert main([*start, "--recipe", f"ka-real@{version + 1}"]) == 2
        err = capsys.readouterr().err
        assert "--recipe: recipe: ka-20 has no approved version" in err
        assert f"--recipe: recipe_version: ka-real@{version + 1} is not approved" in err
        r = _cli("start", "--url", base, "--lot", "C", "--recipe", "ka-real", "--quantity", "2")
        assert r.returncode == 0 and f"2 x ka-real@{version}" in r.stdout, r.stderr
        r = _cli("cancel", "C", "--url", base, "--reason", "rush order first")
        assert r.returncode == 0, r.stderr
        assert "order 3 cancelled: lot C (by mes:operator: rush order first)" in r.stdout
        # a running order is not cancelled: the refusal says to stop or abort it (here it was stopped)
        cell.call(lambda: c.send(Command.RESET, source="test"))
        cell.wait_for(lambda: service.book.running() is not None, 60, "order A running")
        cell.call(lambda: c.send(Command.STOP, source="test"))
        cell.wait_state(State.STOPPED, 60)
        status, reply = _api(f"{base}api/orders/{a['order_id']}/cancel", {"reason": "late"})
        assert status == 409 and reply["field"] == "state" and "(Stop, Abort)" in reply["error"]
        r = _cli("cancel", "A", "--url", base, "--reason", "late")
        assert (
            r.returncode == 2
            and "order 1 (lot A) is running: a running lot is stopped or aborted" in r.stderr
        )
        assert cell.call(lambda: service.book.running()).lot_id == "A"
    with TraceDB(tmp_path / "cell.db", readonly=True) as db, db.reading() as conn:
        rows = {r.lot_id: r for r in conn.execute(sa.text("SELECT * FROM orders"))}
    assert {k: (r.state, r.cancelled_by) for k, r in rows.items()} == {
        "A": ("running", None),
        "B": ("cancelled", "mes:operator"),
        "C": ("cancelled", "mes:operator"),
    }
    assert rows["C"].reason == "rush order first" and rows["C"].t_ended >= rows["C"].t_created
