"""The Lot page of a served cell (`cell serve`) in a real browser: the operator logs in, sees only the approved
recipe version offered, types lot ids and quantities, starts two orders, cancels the second saying why, and,
after Reset, watches the shift view follow the lot in place (the running order, the last orders with their
yield, the shift's totals) until it completes; the HMI stays up after it, and the twin agrees with the trace.
Exercises every form of the service's templates (``SERVICE_TEMPLATES`` of the shift test). Then a changeover
ordered from the Lot page: a ka-20 lot, then a ka-26 one, the feeder purged, the pallet exchanged from the
pallet page."""

from __future__ import annotations

import pytest
from hmi_browser import available, login, wait
from served_service import approve_recipe, served_service
from test_hmi_browser import SERVICE_TEMPLATES, Operator, _check_touch_layout, _template_forms
from test_restart import assert_twin_equals_db

from cell.core.packml import Command, State
from cell.servers import Listen
from cell.trace import TraceDB

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(not available(), reason="needs Debian's chromium and chromium-driver"),
]


@pytest.fixture
def browser(tmp_path):
    pytest.importorskip("selenium.webdriver")
    from hmi_browser import chromium

    driver = chromium(tmp_path / "chromium-profile")
    yield driver
    driver.quit()


@pytest.mark.slow  # a browser and a served cell: several seconds
def test_operator_orders_cancels_and_watches_the_shift_on_the_lot_page(tmp_path, browser):
    from selenium.webdriver.support.ui import Select

    version = approve_recipe(tmp_path / "cell.db", "sim")  # released as an engineer does, before the service
    sections = {"model": {"train_synthetic_images": 6}, "orders": {"require_approved": True}}
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=sections) as (cell, service):
        c = cell.controller
        op = Operator(browser, cell)
        login(browser, op.base, "operator", "operator")
        op.open("lot")
        _check_touch_layout(op, ["order-start", "shift-totals"])
        # the cell takes approved versions only: ka-real's is offered, ka-20 (it compiles, unapproved) is not
        recipe = Select(browser.find_element("id", "order-recipe"))
        assert [o.get_attribute("value") for o in recipe.options] == [f"ka-real@{version}"]
        assert op.text("shift-totals") == "no parts this shift yet"
        for lot, n in (("LOT-B1", 1), ("LOT-B2", 2)):
            browser.find_element("id", "order-lot").send_keys(lot)
            quantity = browser.find_element("id", "order-quantity")
            quantity.clear()
            quantity.send_keys("3")
            op.click("order-start")
            wait(browser, lambda lot=lot, n=n: f"order {n} queued: lot {lot}" in op.flash(), what="queued")
        # an order for a lot id already taken is refused, naming the field
        browser.find_element("id", "order-lot").send_keys("LOT-B1")
        op.click("order-start")
        wait(browser, lambda: "refused: lot_id" in op.flash(), what="the refusal")
        assert f"LOT-B2\tka-real@{version}\t3" in op.text("order-queue")
        # from here on the page is not loaded again: what changes is pushed into it
        browser.execute_script("window.loadedOnce = true")
        browser.find_element("id", "cancel-reason-2").send_keys("wrong quantity")
        op.click("cancel-order-2")
        wait(browser, lambda: op.flash() == "order 2 cancelled: lot LOT-B2", what="the cancellation")
        wait(browser, lambda: "LOT-B2" not in op.text("order-queue"), what="the queue without LOT-B2")
        wait(browser, lambda: "cancelled by hmi:operator: wrong quantity" in op.text("order-table"),
             what="the cancelled order in the last orders")  # fmt: skip
        # the operator's Reset (at the console here: the Lot page stays open) starts LOT-B1
        cell.call(lambda: c.send(Command.RESET, source="console"))
        cell.wait_for(lambda: service.lots_done == ["LOT-B1"], 60, "the lot complete")
        cell.wait_state(State.IDLE)
        wait(browser, lambda: op.text("shift-totals").startswith("3 parts: "), what="the shift's 3 parts")
        wait(browser, lambda: "No order running." in op.text("shift-current"), what="nothing running")
        row = next(r for r in op.text("order-table").splitlines() if r.startswith("1\t"))
        assert row.split("\t")[1:6] == ["LOT-B1", f"ka-real@{version}", "3", "complete", "3"], row
        assert browser.execute_script("return window.loadedOnce === true"), "the page was loaded again"
        totals = cell.call(lambda: service.hub.snapshot())
        assert f"{totals.good} good, {totals.defective} rejected" in op.text("shift-totals")
        cell.call(lambda: c.trace.flush())
        assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db")
    rendered = {r for r in op.rendered if r.split(" ")[0] in ("order", "cancel")}
    assert {r.split(" ")[0] for r in rendered} == _template_forms(SERVICE_TEMPLATES)
    assert rendered <= op.clicked, sorted(rendered - op.clicked)


@pytest.mark.slow  # a browser, a served cell and two lots of two recipes with a changeover between: ~30 s
def test_a_changeover_ordered_from_the_lot_page_purges_asks_for_the_pallet_and_both_lots_complete(
    tmp_path, browser
):
    """The operator orders a lot of ka-20, typing its lot id, and lets it complete; then, from the Lot page
    again, one of ka-26 (another washer size, a pallet of another pitch): the cell purges the feeder and
    asks for the pallet, which still holds ka-20 washers; the operator exchanges it and says so on the
    pallet page; the ka-26 lot completes on the new pallet; the HMI stays up throughout and the twin agrees
    with the trace. The simulated operator changes the hopper's washers; the pallet is the operator's at the
    browser."""
    from selenium.webdriver.support.ui import Select

    quick = {"model": {"train_synthetic_images": 6}}
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=quick, recipe="ka-20") as (
        cell,
        service,
    ):
        c, twin = cell.controller, cell.session.sim.twin
        cell.call(
            lambda: setattr(c.operator, "exchange_pallet", lambda: False)
        )  # the pallet is the operator's
        op = Operator(browser, cell)
        login(browser, op.base, "operator", "operator")

        def order(n: int, lot: str, recipe: str) -> None:
            op.open("lot")
            Select(browser.find_element("id", "order-recipe")).select_by_value(recipe)
            browser.find_element("id", "order-lot").send_keys(lot)
            quantity = browser.find_element("id", "order-quantity")
            quantity.clear()
            quantity.send_keys("3")
            op.click("order-start")
            wait(browser, lambda: f"order {n} queued: lot {lot}" in op.flash(), what=f"{lot} queued")

        order(1, "CH-20", "ka-20")
        op.open("overview")
        op.command(Command.RESET, State.IDLE)  # the first order starts from Idle
        cell.wait_for(lambda: service.lots_done == ["CH-20"], 120, "the ka-20 lot complete")
        cell.wait_state(State.IDLE)
        assert cell.call(lambda: service.book.queued()) == []  # nothing ordered yet: the cell rests in Idle
        pallet_id, on_pallet = c.pallet.pallet_id, len(c.pallet.occupied)
        assert on_pallet == 3
        order(2, "CH-26", "ka-26")
        wait(browser, lambda: "CHANGEOVER_PALLET" in op.text("alarm-badge"), 120, "the changeover's pallet")
        assert service.lots_done == ["CH-20"] and len(c.pallet.occupied) == on_pallet  # nothing of ka-26 yet
        assert twin.surface_parts() == []  # the feeder purged before the new size
        op.open("pallet")
        cell.call(twin.exchange_pallet)  # the full pallet away, an empty one in
        op.confirm("act-pallet", yes=True)
        wait(browser, lambda: "passed to the cell" in op.flash(), what="the exchange taken")
        try:
            cell.wait_for(lambda: service.lots_done == ["CH-20", "CH-26"], 180, "the ka-26 lot complete")
        except AssertionError as exc:
            raise AssertionError(f"{exc}; alarms {c.alarms[-4:]}") from None
        cell.wait_state(State.IDLE)
        op.open("lot")  # the HMI is still up after both lots
        rows = {r.split("\t")[1]: r.split("\t") for r in op.text("order-table").splitlines()[1:] if "\t" in r}
        assert rows["CH-20"][3:5] == ["3", "complete"] and rows["CH-26"][3:5] == ["3", "complete"], rows
        cell.call(lambda: c.trace.flush())
        books = assert_twin_equals_db(twin, tmp_path / "cell.db")
        assert books["floor"] == 0
        orders = cell.call(lambda: service.book.recent())
    by_lot = {o.lot_id: o for o in orders}
    assert by_lot["CH-26"].changeover_s is not None and by_lot["CH-26"].changeover_s > 0
    assert by_lot["CH-20"].source == by_lot["CH-26"].source == "hmi:operator"
    assert c.pallet.pallet_id == pallet_id + 1
    with TraceDB(tmp_path / "cell.db", readonly=True) as db:
        actions = db.operator_actions()
        pallets = {lot: {p.pallet_id for p in db.parts(lot) if p.pallet_id} for lot in ("CH-20", "CH-26")}
    (changeover,) = [a for a in actions if a["action"] == "changeover"]
    detail = changeover["detail"]
    assert (detail["from"], detail["to"]) == ("ka-20", "ka-26") and isinstance(detail["purged_counted"], int)
    assert any(a["action"] == "pallet_exchanged" and "hmi:operator" in str(a) for a in actions), actions
    assert pallets["CH-20"] and pallets["CH-26"] and not pallets["CH-20"] & pallets["CH-26"]
