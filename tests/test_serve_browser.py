"""The Lot page of a served cell (`cell serve`) in a real browser: the operator logs in, types a lot id, chooses
a recipe and a quantity, starts the order, gives Reset, and sees the lot complete in the order table; the HMI
stays up after it, and the twin agrees with the trace. Exercises every form of the service's templates
(``SERVICE_TEMPLATES`` of the shift test)."""

from __future__ import annotations

import pytest
from hmi_browser import available, login, wait
from served_service import served_service
from test_hmi_browser import SERVICE_TEMPLATES, Operator, _template_forms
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
def test_operator_orders_a_lot_from_the_lot_page(tmp_path, browser):
    quick = {"model": {"train_synthetic_images": 6}}
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections=quick) as (cell, service):
        op = Operator(browser, cell)
        login(browser, op.base, "operator", "operator")
        op.open("lot")
        from selenium.webdriver.support.ui import Select

        Select(browser.find_element("id", "order-recipe")).select_by_value("ka-real")
        browser.find_element("id", "order-lot").send_keys("LOT-B1")
        quantity = browser.find_element("id", "order-quantity")
        quantity.clear()
        quantity.send_keys("3")
        op.click("order-start")
        wait(browser, lambda: "order 1 queued: lot LOT-B1" in op.flash(), what="the order queued")
        # an order for a lot id already taken is refused, naming the field
        browser.find_element("id", "order-lot").send_keys("LOT-B1")
        op.click("order-start")
        wait(browser, lambda: "refused: lot_id" in op.flash(), what="the refusal")
        op.open("overview")
        op.command(Command.RESET, State.IDLE)
        cell.wait_for(lambda: service.lots_done == ["LOT-B1"], 60, "the lot complete")
        cell.wait_state(State.IDLE)
        op.open("lot")
        wait(browser, lambda: "complete" in browser.find_element("id", "order-table").text, what="the table")
        assert "LOT-B1" in browser.find_element("id", "order-table").text
        cell.call(lambda: cell.controller.trace.flush())
        assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db")
    rendered = {r for r in op.rendered if r.startswith("order ")}
    assert {r.split(" ")[0] for r in rendered} == _template_forms(SERVICE_TEMPLATES)
    assert rendered <= op.clicked, sorted(rendered - op.clicked)
