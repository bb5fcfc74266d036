"""The web HMI in a real browser: Debian's Chromium driven by selenium (chromedriver), at a touch panel's
1024x768, against a running simulated lot served in-process. Skipped, with the reason, where chromium /
chromium-driver are missing (``scripts/install-system-deps.sh`` installs them).

The operator's test clicks every button and submits every form of every page, and checks that what it
exercised is what the pages render: a form added to a template without a click here fails the test."""

from __future__ import annotations

import asyncio
import re
import sys
import time
from pathlib import Path

import pytest
from hmi_browser import (
    PANEL_PX,
    available,
    chromium,
    label_as_seen,
    login,
    new_part_images,
    state_on_page,
    studio_draft_dirs,
    type_into,
    wait,
    washers_on_page,
)
from served_cell import served_cell

from adapters.errors import DeviceFault
from cell.core.packml import Command, State, UnitMode
from cell.recipe import derive_recipe, load_recipe
from cell.servers import Listen

TEMPLATES = Path(__file__).resolve().parents[1] / "cell" / "hmi" / "templates"
MIN_CONTROL_PX = 48

pytestmark = [
    pytest.mark.browser,
    pytest.mark.skipif(
        not available(),
        reason="needs Debian's chromium and chromium-driver (sh scripts/install-system-deps.sh)",
    ),
]

#: Every form on the page and its submit buttons, named as the coverage counts them: the form's data-form
#: (data-where: which question), the button's name=value.
RENDERED_JS = """
const out = [];
for (const f of document.querySelectorAll('form')) {
  const form = (f.dataset.form || '?' + f.getAttribute('action')) + (f.dataset.where ? '[' + f.dataset.where + ']' : '');
  for (const b of f.querySelectorAll('button')) out.push(form + ' ' + (b.name || '') + '=' + (b.value || ''));
}
for (const b of document.querySelectorAll('button')) if (!b.form) out.push('#' + b.id);
return out;
"""
IDENTITY_JS = """
const b = arguments[0], f = b.form;
if (!f) return '#' + b.id;
const form = (f.dataset.form || '?' + f.getAttribute('action')) + (f.dataset.where ? '[' + f.dataset.where + ']' : '');
return form + ' ' + (b.name || '') + '=' + (b.value || '');
"""
TEXT_JS = "const e = document.getElementById(arguments[0]); return e ? e.innerText.trim() : ''"
CLEAR_FLASH_JS = "document.getElementById('flash').textContent = ''"
#: how the flash ends between a post and the cell's reply
SENT = ": sent, waiting for the cell"
IMAGES_JS = "return [...document.images].map(i => i.complete && i.naturalWidth > 0)"
#: Boxes of the controls (buttons, text inputs, links) and of the elements that must be above the fold.
BOXES_JS = """
const box = e => { const r = e.getBoundingClientRect(); return [r.left, r.top, r.right, r.bottom]; };
const shown = e => e.offsetParent !== null || e.closest('dialog[open]');
return {
  controls: [...document.querySelectorAll('button, input:not([type=hidden]), a')].filter(shown)
      .map(e => [e.id || e.textContent.trim().slice(0, 30), ...box(e)]),
  must_see: arguments[0].map(id => { const e = document.getElementById(id); return [id, ...(e ? box(e) : [])]; }),
  viewport: [innerWidth, innerHeight, scrollX, scrollY],
  header_px: document.querySelector('header') ? document.querySelector('header').getBoundingClientRect().height : 0,
};
"""


@pytest.fixture
def browser(tmp_path):
    pytest.importorskip("selenium.webdriver")
    driver = chromium(tmp_path / "chromium-profile")
    yield driver
    driver.quit()


class Operator:
    """The operator at the panel: clicks by element id (or element), and books what the pages rendered and
    what was clicked."""

    def __init__(self, driver, cell) -> None:
        self.d = driver
        self.cell = cell
        self.base = cell.urls["hmi"]
        self.rendered: set[str] = set()
        self.clicked: set[str] = set()
        self.states: list[State] = []  # every state the cell entered, as the runner's machine reports them
        cell.call(
            lambda: cell.controller.machine.add_listener(lambda _o, new, _t, _d: self.states.append(new))
        )

    def look(self) -> None:
        self.rendered |= set(self.d.execute_script(RENDERED_JS))

    def open(self, page: str) -> None:
        self.d.get(self.base + ("" if page == "overview" else page))
        wait(self.d, lambda: self.d.find_elements("id", "state"), what=f"the {page} page")
        self.look()

    def click(self, what: str, *, unless=None, timeout_s: float = 20.0) -> bool:
        """Click the button ``what`` (an id, or a CSS selector) once it is shown and enabled; False (no click)
        if ``unless()`` comes true first."""
        self.look()
        by = "css selector" if what[0] in "#[" or " " in what else "id"

        def find_and_click():
            if unless is not None and unless():
                return "not clicked"
            el = self.d.find_element(by, what)
            if not (el.is_displayed() and el.is_enabled()):
                return False
            identity = self.d.execute_script(IDENTITY_JS, el)
            el.click()
            self.clicked.add(identity)
            return "clicked"

        return wait(self.d, find_and_click, timeout_s, what=f"{what} enabled") == "clicked"

    def pallet_full(self) -> bool:
        c = self.cell.controller
        return c.state == State.SUSPENDED and c.active_alarm == "PALLET_FULL"

    def command(self, cmd: Command, then: State, timeout_s: float = 20.0) -> None:
        """Click ``cmd``, read the cell's reply, and wait until the cell has entered ``then`` (a state it may
        leave at once, as Execute for a Suspend when the pallet is full: the runner's own record says it was
        entered). A pallet that fills meanwhile is exchanged first, and the command given again, as an
        operator would; any other refusal fails."""
        n = len(self.states)
        c = self.cell.controller
        for _ in range(3):
            if self.pallet_full():
                self.exchange_pallet()
            if not self.d.find_elements("id", f"cmd-{cmd.label.lower()}"):
                self.open("overview")  # the commands are there (a pallet exchange may have led elsewhere)
            self.d.execute_script(CLEAR_FLASH_JS)
            if not self.click(f"cmd-{cmd.label.lower()}", unless=self.pallet_full):
                continue
            try:  # the page says at once what it sent
                wait(self.d, self.flash, 5.0, what=f"{cmd.label} sent")
            except AssertionError:
                continue  # the tap fell on the button just as a push disabled it (the state moved on)
            try:
                reply = wait(self.d, self.answered, timeout_s, what=f"the reply to {cmd.label}")
            except AssertionError as exc:
                raise AssertionError(f"{exc}; {self.diagnosis()}") from None
            if reply.startswith("refused") and self.pallet_full():
                continue
            assert reply == f"{cmd.label}: done", f"{cmd.label} answered {reply!r} in {c.state.label}"
            wait(self.d, lambda: then in self.states[n:], timeout_s,
                 what=f"{cmd.label} -> {then.label} (cell in {c.state.label}, alarm {c.active_alarm})")  # fmt: skip
            return
        raise AssertionError(f"{cmd.label}: the pallet filled at each try")

    def diagnosis(self) -> str:
        """What the page and the cell say now: for a failure's message."""
        c = self.cell.controller
        try:
            pending = self.cell.call(lambda: not c.commands.empty(), timeout_s=5.0)
        except Exception as exc:  # noqa: BLE001 - a loop that does not answer is the finding
            pending = f"unknown: the cell's loop did not answer ({type(exc).__name__})"
        return (
            f"flash {self.flash()!r}; cell in {c.state.label}, alarm {c.active_alarm}, commands pending {pending}, "
            f"the last states {[s.label for s in self.states[-8:]]}"
        )

    def until(self, predicate, what: str, timeout_s: float = 60.0) -> None:
        """Wait for ``predicate()``, exchanging each pallet that fills meanwhile, as an operator would."""
        c = self.cell.controller
        t_end = time.monotonic() + timeout_s
        while not predicate():
            assert time.monotonic() < t_end, (
                f"{what} not reached in {timeout_s} s; cell in {c.state.label}, alarm {c.active_alarm}"
            )
            if c.state == State.SUSPENDED and c.active_alarm == "PALLET_FULL":
                self.exchange_pallet()
            time.sleep(0.05)

    def exchange_pallet(self) -> None:
        """Take the full pallet away, put an empty one in place, say so on the pallet page (and confirm)."""
        c = self.cell.controller
        pallet_id = c.pallet.pallet_id
        self.open("pallet")
        self.cell.call(self.cell.session.sim.twin.exchange_pallet)
        self.confirm("act-pallet", yes=True)
        self.cell.wait_for(lambda: c.pallet.pallet_id == pallet_id + 1, what="the new pallet")

    def sees_state(self, state: State, timeout_s: float = 20.0) -> None:
        wait(self.d, lambda: state_on_page(self.d) == state.label, timeout_s, what=state.label)

    def flash(self) -> str:
        return self.text("flash")

    def answered(self) -> str | None:
        """The cell's reply in the flash; None while the page only says what it sent."""
        text = self.flash()
        return None if not text or text.endswith(SENT) else text

    def text(self, element_id: str) -> str:
        """The text of ``element_id`` as the page holds it now (read in one step: no element to go stale)."""
        return self.d.execute_script(TEXT_JS, element_id)

    def confirm(self, button_id: str, *, yes: bool) -> str:
        """Click a button that asks first; answer the question; the question's text."""
        self.click(button_id)
        dialog = wait(self.d, lambda: (e := self.d.find_element("id", "confirm")).is_displayed() and e)
        question = dialog.find_element("id", "confirm-text").text
        self.look()
        self.click("confirm-yes" if yes else "confirm-no")
        wait(self.d, lambda: not dialog.is_displayed(), what="the question closed")
        return question

    def boxes(self, must_see: list[str]) -> dict:
        return self.d.execute_script(BOXES_JS, must_see)


def _check_touch_layout(op: Operator, must_see: list[str]) -> None:
    """Every control at least 48 px high; ``must_see`` inside the 1024x768 viewport, unscrolled."""
    b = op.boxes(must_see)
    assert b["viewport"] == [*PANEL_PX, 0, 0], b["viewport"]
    small = [
        (name, round(bottom - top))
        for name, _l, top, _r, bottom in b["controls"]
        if bottom - top < MIN_CONTROL_PX
    ]
    assert not small, f"controls under {MIN_CONTROL_PX} px high: {small}"
    assert b["header_px"] < 2 * MIN_CONTROL_PX, f"the header wraps: {b['header_px']} px high"
    width, height = PANEL_PX
    for name, *box in b["must_see"]:
        assert box, f"#{name} not on the page"
        left, top, right, bottom = box
        assert min(left, top) >= 0 and right <= width and bottom <= height, f"#{name} at {box}: scroll needed"


def _lose_next_confirmation(cell, where: str, *, dropped: bool) -> dict:
    """The part-present read after the next release onto the pallet (``where`` "slot") or into the reject bin
    ("bin") fails with a Modbus exception: the cell cannot tell where the washer went, aborts, and asks the
    operator. ``dropped``: the washer slipped from the fingers just before (it lies on the floor), so the true
    answer is "not there". Returns what is known once that release has come: ``bin_before``, the washers in
    the bin just before it (a reject released meanwhile is counted)."""
    s = cell.session
    robot, io, twin = s.sim.devices.robot, s.sim.devices.io, s.sim.twin
    kind = "place" if where == "slot" else "reject"
    release = not s.controller.settings.grip_with_open
    gripper, read = robot.gripper, io.read_inputs
    # the runner's task, whose next read fails (the interlock monitor polls the same inputs)
    armed = {"by": None}

    async def gripper_once(open_: bool) -> None:
        part = s.controller.core.in_flight
        if open_ == release and part is not None and part.intent is not None and part.intent.kind == kind:
            del robot.gripper
            if dropped:
                assert twin.drop_held("slipped from the fingers")
            armed["by"] = asyncio.current_task()
            armed["bin_before"] = twin.where()["reject_bin"]
        return await gripper(open_)

    def for_the_guard() -> bool:
        """Called by the motion guard's fresh read of the interlocks (not the part-present check)."""
        frame = sys._getframe(2)
        while frame is not None:
            if frame.f_code.co_name == "fresh" and frame.f_code.co_filename.endswith("interlock_monitor.py"):
                return True
            frame = frame.f_back
        return False

    async def read_once():
        if armed["by"] is not None and armed["by"] is asyncio.current_task() and not for_the_guard():
            del io.read_inputs
            raise DeviceFault(io.name, "Modbus exception 4 (device failure)", code="MODBUS_4")
        return await read()

    def arm():
        robot.gripper, io.read_inputs = gripper_once, read_once

    cell.call(arm)
    return armed


def _answer_a_question(op: Operator, cell, where: str, *, dropped: bool) -> None:
    """A release the cell cannot confirm, the Abort, the operator's Clear, Reset, Start from the HMI, and the
    true answer from the pallet page."""
    c, twin = cell.controller, cell.session.sim.twin
    lost = _lose_next_confirmation(cell, where, dropped=dropped)
    op.until(lambda: c.state == State.ABORTED, f"the unconfirmed {where}")
    op.open("overview")
    op.sees_state(State.ABORTED)
    op.command(Command.CLEAR, State.STOPPED)
    op.command(Command.RESET, State.IDLE)
    op.command(Command.START, State.EXECUTE)
    (q,) = c.questions
    assert q.where == where
    if where == "slot":
        there = cell.call(lambda: (q.pallet_id, *q.slot) in twin.pallet_contents())
    else:  # the cell is stopped since: the bin holds one more than just before the unconfirmed drop, or not
        there = cell.call(lambda: twin.where()["reject_bin"]) == lost["bin_before"] + 1
    assert there is not dropped
    op.open("pallet")
    op.click(f"form[data-form=answer][data-where={where}] button[value={'yes' if there else 'no'}]")
    wait(op.d, lambda: not c.questions, what="the answer taken")


#: The pages of the engineer's Recipes area: their forms are exercised by the engineer's test, the others by the
#: operator's; login and logout by both.
STUDIO_TEMPLATES = ("recipes.html", "recipe.html", "recipe_version.html", "recipe_label.html")
#: Templates rendered only by a served cell (`cell serve`): their forms are exercised by test_serve_browser.py.
SERVICE_TEMPLATES = frozenset({"_orders.html", "_orders_live.html"})


def _template_forms(names=None) -> set[str]:
    """The data-form of every <form> in the templates (each has one) but the service's; ``names``: only those
    templates."""
    paths = [
        p
        for p in sorted(TEMPLATES.glob("*.html"))
        if (p.name in names if names else p.name not in SERVICE_TEMPLATES)
    ]
    text = "".join(p.read_text(encoding="utf-8") for p in paths)
    forms = re.findall(r"<form\b[^>]*>", text)
    named = [re.search(r'data-form="([^"]+)"', f) for f in forms]
    assert all(named), [f for f, n in zip(forms, named, strict=True) if n is None]
    return {n.group(1) for n in named}


@pytest.mark.slow  # ~25 s of CPU: a shift through every control of the HMI
def test_operator_runs_a_shift_from_the_browser_with_every_control(tmp_path, browser):
    small_pallet = derive_recipe(load_recipe("ka-real"), ["pallet.rows=2", "pallet.cols=3"])
    nobody_else = {"simulation": {"operator": False, "defect_rate": 0.5}}  # rejects come often
    quick = {"model": {"train_synthetic_images": 6}}  # the HMI is under test, not the classifier
    t0 = time.monotonic()
    with served_cell(
        tmp_path, Listen(hmi="127.0.0.1:0"), autostart=False, time_scale=0.0, sections=nobody_else | quick,
        recipe=small_pallet, exit_states=frozenset(),  # the HMI stays up after the Complete below
    ) as cell:  # fmt: skip
        c = cell.controller
        op = Operator(browser, cell)
        browser.get(op.base + "login")
        op.look()
        _check_touch_layout(op, ["login"])
        login(browser, op.base, "operator", "operator")
        op.clicked.add("login =")
        op.look()
        assert state_on_page(browser) == "Stopped"
        assert browser.find_element("css selector", "svg.packml g.lit").get_attribute("id") == "st-Stopped"
        # what the state table refuses is disabled, and says why
        start = browser.find_element("id", "cmd-start")
        assert not start.is_enabled() and start.get_attribute("title") == "Start is not accepted in Stopped"

        for mode in (UnitMode.MAINTENANCE, UnitMode.MANUAL, UnitMode.PRODUCTION):
            op.click(f"mode-{mode.label.lower()}")
            wait(browser, lambda m=mode: op.text("mode") == m.label, what=mode.label)
            assert c.machine.mode == mode

        op.command(Command.RESET, State.IDLE)
        op.command(Command.START, State.EXECUTE)
        # the operator's Suspend holds until their Unsuspend
        op.command(Command.SUSPEND, State.SUSPENDED)
        done = c.stats.parts_done
        time.sleep(1.2)  # the undo came after 1 s
        assert state_on_page(browser) == "Suspended" and c.state == State.SUSPENDED
        assert c.stats.parts_done == done
        op.command(Command.UNSUSPEND, State.EXECUTE)
        op.command(Command.HOLD, State.HELD)
        op.command(Command.UNHOLD, State.EXECUTE)

        # the guard door opens: the cell holds; Unhold is refused, and its tooltip says it is the door
        cell.call(lambda: setattr(cell.session.sim.twin, "door_closed", False))
        op.sees_state(State.HELD)

        # found anew at each look: a live update replaces the button (an old reference goes stale)
        def unhold_naming_the_door():
            button = browser.find_element("id", "cmd-unhold")
            return button if "door" in button.get_attribute("title") else None

        unhold = wait(browser, unhold_naming_the_door, what="the door in Unhold's tooltip")
        assert not unhold.is_enabled() and "not accepted" not in unhold.get_attribute("title")
        cell.call(lambda: setattr(cell.session.sim.twin, "door_closed", True))
        op.command(Command.UNHOLD, State.EXECUTE)

        # the pallet of 3 fills: the alarm, the state and the commands fit the panel without scrolling
        op.open("overview")
        wait(
            browser,
            lambda: "PALLET_FULL" in op.text("alarm-badge"),
            60,
            "PALLET_FULL",
        )
        op.sees_state(State.SUSPENDED)
        badge = op.text("alarm-badge")
        assert "Pallet exchanged" in badge and "type" not in badge and "`" not in badge  # HMI words only
        commands = [f"cmd-{cmd.label.lower()}" for cmd in Command]
        _check_touch_layout(op, ["state", "alarm-badge", "active-alarms", *commands])
        op.click("#active-alarms button[value=ack]")
        wait(
            browser,
            lambda: "acknowledged by hmi:operator" in op.text("active-alarms"),
        )

        # the pallet page: exchanging asks first; Cancel sends nothing
        op.open("pallet")
        _check_touch_layout(op, ["state", "alarm-badge", "act-pallet", "act-bin", "act-hopper"])
        pallet_id, done = c.pallet.pallet_id, c.stats.parts_done
        question = op.confirm("act-pallet", yes=False)
        assert f"pallet {pallet_id} (6 parts)" in question
        wait(browser, lambda: op.flash().startswith("cancelled"), what="the cancel")
        time.sleep(0.3)
        assert c.pallet.pallet_id == pallet_id and c.state == State.SUSPENDED
        # the full pallet goes away, an empty one comes: the lot continues onto it
        cell.call(cell.session.sim.twin.exchange_pallet)
        op.confirm("act-pallet", yes=True)
        wait(browser, lambda: "passed to the cell" in op.flash(), what="the exchange taken")
        cell.wait_for(
            lambda: c.pallet.pallet_id == pallet_id + 1 and c.stats.parts_done > done, 30, "a new part"
        )
        op.sees_state(State.EXECUTE)
        wait(
            browser, lambda: browser.find_element("css selector", "svg.pallet g.occupied"), what="new pallet"
        )
        op.confirm("act-bin", yes=True)
        wait(browser, lambda: "bin: passed to the cell" in op.flash(), what="the bin emptied")
        op.click("act-hopper")
        wait(browser, lambda: "hopper: passed to the cell" in op.flash(), what="the refill taken")

        # the cell's questions, each answered from the pallet page
        _answer_a_question(op, cell, "slot", dropped=False)
        _answer_a_question(op, cell, "bin", dropped=True)
        _answer_a_question(op, cell, "slot", dropped=True)
        _answer_a_question(op, cell, "bin", dropped=False)

        op.until(lambda: c.state == State.EXECUTE, "Execute")
        op.command(Command.STOP, State.STOPPED, timeout_s=30)
        op.command(Command.ABORT, State.ABORTED)
        op.command(Command.CLEAR, State.STOPPED)
        # Complete (CntrlCmd 10) ends the lot early: the washer in the gripper is finished first
        op.command(Command.RESET, State.IDLE)
        op.command(Command.START, State.EXECUTE)
        op.command(Command.COMPLETE, State.COMPLETE, timeout_s=30)
        for page in ("cameras", "parts", "alarms", "lot"):
            op.open(page)
            _check_touch_layout(op, ["state"])
            if page == "cameras":  # both pictures, with their overlays, and the verdict
                wait(
                    browser,
                    lambda: browser.execute_script(IMAGES_JS) == [True, True],
                    what="the camera images",
                )
                assert "Verdict:" in op.text("verdict")
            elif page == "lot":
                assert browser.find_elements("css selector", "figure svg.chart")
        op.open("parts")
        browser.find_element("css selector", "table.parts a").click()  # a part's record
        wait(browser, lambda: browser.find_elements("css selector", "table.record"), what="the part's record")
        op.look()
        _check_touch_layout(op, ["state"])
        op.click("logout")
        wait(browser, lambda: browser.find_elements("id", "login"), what="the login page")
        c_state = c.state
    assert c_state == State.COMPLETE
    # every form of every page was submitted, and every button of each clicked
    operator_forms = _template_forms() - _template_forms(STUDIO_TEMPLATES)
    assert {r.split(" ")[0].split("[")[0] for r in op.rendered if not r.startswith("#")} == operator_forms
    assert op.clicked == op.rendered, (
        f"not exercised: {sorted(op.rendered - op.clicked)}; not rendered: {sorted(op.clicked - op.rendered)}"
    )
    print(f"{len(op.clicked)} controls exercised in {time.monotonic() - t0:.1f} s")


@pytest.mark.slow  # a few seconds: the fast suite stays under its budget
def test_viewer_sees_every_button_disabled(tmp_path, browser):
    with served_cell(tmp_path, Listen(hmi="127.0.0.1:0"), autostart=False) as cell:
        login(browser, cell.urls["hmi"], "viewer", "viewer")
        buttons = browser.find_elements("css selector", "form.commands button, form.modes button")
        assert len(buttons) == len(Command) + len(UnitMode)
        assert not any(b.is_enabled() for b in buttons)
        assert {b.get_attribute("title") for b in buttons} == {"viewer: read-only"}
        assert cell.controller.state == State.STOPPED


def _error_at(driver, path: str) -> str:
    return driver.find_element("css selector", f'.field-error[data-for="{path}"]').text


@pytest.mark.slow  # ~45 s: renders, uploads labelled by clicks, a training, a qualification, a lot
def test_engineer_makes_a_recipe_from_images_and_an_operator_runs_a_lot_of_it(tmp_path, browser):
    """On a served cell (`cell serve`, approved versions only): ka-21 from ka-20, the form checked as typed (the
    broken rule at its field); the geometry measured from an uploaded close-up (rendered by the simulator);
    feeder images rendered from that geometry (labelled with the simulator's truth, one too many deleted) and
    one uploaded and labelled washer by washer by clicks; a model trained on them; the approval refused before
    a qualification; qualified and approved; every form of the Recipes area submitted. Then, with no restart,
    an operator finds ka-21's approved version offered on the Lot page, orders a lot of it, and the lot runs
    with the model the approval pinned: it completes and the twin agrees with the trace DB."""
    from selenium.webdriver.support.select import Select
    from served_service import served_service
    from test_restart import assert_twin_equals_db

    from cell.recipe_release import approved_versions, versions
    from cell.trace import TraceDB

    quick = {"model": {"train_synthetic_images": 6}, "orders": {"require_approved": True}}
    hmi = studio_draft_dirs(tmp_path)
    closeup_png, feeder_png, feeder_truth = new_part_images(tmp_path)
    t0 = time.monotonic()
    with served_service(tmp_path, Listen(hmi="127.0.0.1:0"), sections={"hmi": hmi} | quick) as (
        cell,
        service,
    ):
        eng = Operator(browser, cell)
        browser.get(eng.base + "login")
        eng.look()
        login(browser, eng.base, "engineer", "engineer")
        eng.clicked.add("login =")
        assert not browser.find_element("id", "cmd-start").is_enabled()  # an engineer commands nothing
        eng.open("recipes")
        _check_touch_layout(eng, ["new-recipe"])
        assert Select(browser.find_element("id", "new-base")).first_selected_option.text == "ka-20"
        type_into(browser, "name", "ka-21")
        eng.click("new-recipe")
        wait(browser, lambda: "created ka-21 v1 from ka-20" in eng.flash(), what="ka-21 created")
        eng.look()
        assert "not yet: ka-21 v1 was never qualified" in browser.find_element("id", "approve-why").text

        # checked as typed: the rule that broke, at its field; nothing written
        type_into(browser, "geometry.od_mm", "21.5")
        wait(browser, lambda: "must be (od_mm - root_d_mm) / 2" in _error_at(browser, "geometry.tooth_length_mm"),
             what="the tooth length rule at its field")  # fmt: skip
        type_into(browser, "geometry.od_mm", "20.0")
        wait(browser, lambda: browser.find_element("id", "check-state").text == "every rule holds")
        assert _error_at(browser, "geometry.tooth_length_mm") == ""

        # a training on rendered scenes is bounded (the training itself: test_hmi_studio.py)
        type_into(browser, "images", "1")
        eng.click("train")
        wait(
            browser,
            lambda: "refused: images = '1': must be a whole number 2..64" in eng.flash(),
            what="the bound",
        )

        # a file over the upload limit is refused by the page itself, saying both sizes (sent, it would be cut off)
        too_big = tmp_path / "too-big.png"
        too_big.write_bytes(b"\0" * (9 * 1024 * 1024))
        browser.find_element("id", "upload-closeup-file").send_keys(str(too_big))
        eng.click("upload-closeup")
        wait(
            browser,
            lambda: eng.flash() == "refused: too-big.png is 9.0 MiB; an image may be at most 8.0 MiB",
            what="the size refused",
        )
        # the close-up of the new part, uploaded; its geometry measured, accepted as proposed: v2
        browser.find_element("id", "upload-closeup-file").send_keys(str(closeup_png))
        type_into(browser, "px_per_mm", "29.5")
        eng.click("upload-closeup")
        wait(
            browser,
            lambda: "uploaded part-closeup.png (900 x 700 px, a good part" in eng.flash(),
            30,
            "the upload",
        )
        eng.look()
        Select(browser.find_element("id", "measure-closeup")).select_by_value("part-closeup.png")
        type_into(browser, "px_per_mm", "29.5")
        eng.click("measure")
        wait(browser, lambda: "review it, then save" in eng.flash(), 30, "the proposed geometry")
        assert browser.find_element("name", "geometry.tooth_count").get_attribute("value") == "15"
        eng.click("save")
        wait(browser, lambda: "saved ka-21 v2" in eng.flash(), what="v2 saved")
        # close-ups of v2's geometry, a good part and a defective one, labelled for the qualification below
        type_into(browser, "closeups", "2")
        eng.click("render-closeups")
        wait(browser, lambda: "rendered closeup-1.png, closeup-2.png" in eng.flash(), 60, "the close-ups")
        assert "closeup-2.png" in browser.find_element("id", "measure-closeup").text
        # each inspected with the recipe as the form holds it: the defective one is judged so, as its label says
        Select(browser.find_element("id", "inspection-image")).select_by_value("closeup-2.png")
        wait(
            browser,
            lambda: (
                lambda t: t.startswith("closeup-2.png: defective") and t.endswith("agrees with its label")
            )(eng.text("inspection-state")),
            30,
            "closeup-2.png inspected",
        )
        shown = "const i = document.getElementById('inspection-img'); return [i.src, i.complete && i.naturalWidth]"
        wait(browser, lambda: (lambda src, w: "image=closeup-2.png" in src and w == 1360)(*browser.execute_script(shown)),
             what="the drawing of closeup-2.png")  # fmt: skip

        # feeder images: 4 rendered from the geometry (the simulator's truth as labels; a fifth deleted), 1
        # uploaded
        type_into(browser, "feeder_images", "5")
        eng.click("render")
        wait(browser, lambda: "rendered rendered-1.png, rendered-2.png" in eng.flash(), 60, "the rendering")
        Select(browser.find_element("id", "delete-image")).select_by_value("feeder/rendered-5.png")
        eng.click("delete-image-button")
        wait(browser, lambda: "deleted feeder/rendered-5.png and its labels" in eng.flash(), what="deleted")
        assert "rendered-5.png" not in browser.find_element("id", "feeder-images").text
        # the preview: a feeder image identified by the server with the recipe as the form holds it
        Select(browser.find_element("id", "preview-image")).select_by_value("rendered-2.png")
        shown = (
            "const i = document.getElementById('preview-img'); return [i.src, i.complete && i.naturalWidth]"
        )
        wait(browser, lambda: (lambda src, w: "image=rendered-2.png" in src and w > 0)(*browser.execute_script(shown)),
             what="the preview of rendered-2.png")  # fmt: skip
        browser.find_element("id", "upload-feeder-file").send_keys(str(feeder_png))
        eng.click("upload-feeder")
        wait(browser, lambda: "click each washer to label it" in eng.flash(), 30, "the feeder image's page")
        assert all(label == "unlabelled" for label, *_ in washers_on_page(browser))
        label_as_seen(browser, feeder_truth)  # washer by washer, as the engineer sees each part
        assert "0 unlabelled" in browser.find_element("id", "label-summary").text
        browser.find_element("id", "back-to-recipe").click()
        wait(browser, lambda: browser.find_elements("id", "train-labelled"), what="the recipe page")
        eng.look()
        eng.click("train-labelled", timeout_s=120)
        wait(
            browser,
            lambda: "trained on the labelled images" in eng.flash(),
            180,
            "the training on the labels",
        )
        assert "qualifies; saved models/ka-21-" in eng.flash()
        eng.click("save")
        wait(browser, lambda: "saved ka-21 v3" in eng.flash(), what="v3 saved with its model")

        # not qualified yet: no approval, and the page says why (a failed qualification: test_hmi_studio.py)
        eng.click("approve")
        wait(browser, lambda: "refused: ka-21 v3 was never qualified" in eng.flash(), what="the refusal")
        eng.click("qualify")
        wait(browser, lambda: "ka-21 v3 qualifies" in eng.flash(), 60, "the qualification")
        eng.click("approve")
        wait(browser, lambda: "approved ka-21 v3 for production" in eng.flash(), what="the approval")
        assert "approved by hmi:engineer" in browser.find_element("id", "release").text
        assert "/models/ka-21-" in browser.find_element("id", "model-pin").text  # its lots' model

        # the first version stays readable
        browser.find_element("css selector", 'a[href="/recipes/ka-21/v/1"]').click()
        wait(browser, lambda: "tooth_count: 21" in browser.find_element("id", "version-yaml").text)
        eng.look()
        eng.click("logout")
        wait(browser, lambda: browser.find_elements("id", "login"), what="the login page")
        with TraceDB(tmp_path / "cell.db", readonly=True, cell_id="sim") as db:
            (released,) = approved_versions(db, "ka-21")
        assert released.version == 3 and released.approval.by == "hmi:engineer"
        assert released.recipe().geometry.tooth_count == 15
        forms = {
            r for r in eng.rendered if not r.startswith("#")
        }  # the dialog's buttons: the operator's test
        assert {r.split(" ")[0] for r in forms} == _template_forms(STUDIO_TEMPLATES) | {"login", "logout"}
        assert forms <= eng.clicked, f"not exercised: {sorted(forms - eng.clicked)}"
        print(f"{len(forms)} controls of the Recipes area exercised in {time.monotonic() - t0:.1f} s")

        # the same cell, not restarted: the operator orders a lot of the approved ka-21 on the Lot page
        op = Operator(browser, cell)
        login(browser, op.base, "operator", "operator")
        op.open("lot")
        offered = Select(browser.find_element("id", "order-recipe"))
        assert [o.get_attribute("value") for o in offered.options] == ["ka-21@3"]
        browser.find_element("id", "order-lot").send_keys("LOT-KA21")
        quantity = browser.find_element("id", "order-quantity")
        quantity.clear()
        quantity.send_keys("3")
        op.click("order-start")
        wait(browser, lambda: "order 1 queued: lot LOT-KA21" in op.flash(), what="the order")
        op.open("overview")
        op.command(Command.RESET, State.IDLE)  # the service starts the queued lot from Idle
        op.until(lambda: service.lots_done == ["LOT-KA21"], "the lot of ka-21", 120)
        cell.wait_state(State.IDLE)
        books = cell.call(
            lambda: (
                cell.controller.trace.flush(),
                assert_twin_equals_db(cell.session.sim.twin, tmp_path / "cell.db"),
            )
        )[1]
    assert books["pallet"] + books["reject_bin"] == 3 and books["floor"] == 0
    with TraceDB(tmp_path / "cell.db", readonly=True, cell_id="sim") as db:
        (lot,) = [x for x in db.lots() if x.lot_id == "LOT-KA21"]
        ran = {v.version: v.lots for v in versions(db, "ka-21")}
    assert (lot.recipe_name, lot.recipe_digest, lot.end_state) == ("ka-21", released.digest, "complete")
    recipe_file = Path(hmi["recipes_dir"]) / "ka-21.yaml"
    assert lot.model_version.startswith(
        load_recipe(recipe_file).model_path().stem + ":"
    )  # the model the engineer trained, pinned by the approval (the cell config names none)
    assert "LOT-KA21" in ran[3]
    print(f"the lot of ka-21 done at {time.monotonic() - t0:.1f} s")
