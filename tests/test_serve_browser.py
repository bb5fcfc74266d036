"""The Lot page of a served cell (`cell serve`) in a real browser: the operator logs in, sees only the approved
recipe version offered, types lot ids and quantities, starts two orders, cancels the second saying why, and,
after Reset, watches the shift view follow the lot in place (the running order, the last orders with their
yield, the shift's totals) until it completes; the HMI stays up after it, and the twin agrees with the trace.
Exercises every form of the service's templates (``SERVICE_TEMPLATES`` of the shift test)."""

from __future__ import annotations

import pytest
from hmi_browser import available, login, wait
from served_service import approve_recipe, served_service
from test_hmi_browser import SERVICE_TEMPLATES, Operator, _check_touch_layout, _template_forms
from test_restart import assert_twin_equals_db

from cell.core.packml import Command, State
from cell.servers import Listen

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
