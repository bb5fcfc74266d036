"""A running in-process simulated cell (``cells/sim.yaml``) with its operator servers, in a background thread,
for the tests that talk to it the way an outside client does (browser, OPC UA client, mbpoll)."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from cell.config import load_config
from cell.core.packml import State
from cell.recipe import load_recipe
from cell.servers import Listen, operator_servers
from cell.session import open_session


@dataclass
class ServedCell:
    session: object
    urls: dict[str, str]
    loop: asyncio.AbstractEventLoop

    @property
    def controller(self):
        return self.session.controller

    def call(self, fn, *args, timeout_s: float = 10.0):
        """Run ``fn(*args)`` (a plain function or a coroutine function) in the cell's loop; its result."""

        async def run():
            out = fn(*args)
            return await out if asyncio.iscoroutine(out) else out

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout_s)

    def wait_for(self, predicate, timeout_s: float = 20.0, what: str = "condition") -> None:
        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.call(predicate):
                return
            time.sleep(0.05)
        raise AssertionError(f"{what} not reached in {timeout_s} s; cell in {self.controller.state.label}")

    def wait_state(self, state: State, timeout_s: float = 20.0) -> None:
        self.wait_for(lambda: self.controller.state == state, timeout_s, f"state {state.label}")


@contextlib.contextmanager
def served_cell(
    tmp_path: Path,
    listen: Listen,
    *,
    parts: int = 400,
    time_scale: float = 0.05,
    autostart: bool = True,
    config: str = "sim",
    sections: dict | None = None,
    recipe=None,
    exit_states: frozenset[State] = frozenset({State.COMPLETE}),
    lot_id: str = "LOT-SRV",
) -> Iterator[ServedCell]:
    """``sections``: changes to config sections, e.g. ``{"packtags_modbus": {"writes_enabled": False}}``;
    ``recipe``: a recipe (``cell.recipe.Recipe``) instead of ``ka-real``; ``exit_states``: where the run ends
    by itself (none: the cell serves until the test leaves, even after a Complete)."""
    cfg, path = load_config(config)
    session = open_session(
        with_sections(cfg, sections),
        path,
        recipe if recipe is not None else load_recipe("ka-real"),
        db_path=tmp_path / "cell.db",
        lot_id=lot_id,
        parts=parts,
        time_scale=time_scale,
    )

    async def run_servers(urls_ready) -> None:
        async with operator_servers(session, listen) as served:
            urls_ready(served.urls)
            await session.run(exit_states, autostart=autostart)

    with in_thread(session, run_servers) as cell:
        yield cell


def with_sections(cfg, sections: dict | None):
    """``cfg`` with the changes ``sections`` names, e.g. ``{"packtags_modbus": {"writes_enabled": False}}``."""
    for name, changes in (sections or {}).items():
        cfg = cfg.model_copy(update={name: getattr(cfg, name).model_copy(update=changes)})
    return cfg


@contextlib.contextmanager
def in_thread(session, run_servers) -> Iterator[ServedCell]:
    """Run ``run_servers(urls_ready)`` on an event loop of its own thread; it calls ``urls_ready(urls)`` once its
    servers listen. The cell is shut down and the thread joined when the test leaves."""
    loop = asyncio.new_event_loop()
    ready: dict = {}
    started = threading.Event()

    def urls_ready(urls) -> None:
        ready["urls"] = urls
        started.set()

    async def main():
        try:
            await run_servers(urls_ready)
        except BaseException as exc:
            ready["error"] = exc
            started.set()
            raise

    thread = threading.Thread(target=lambda: loop.run_until_complete(main()), daemon=True)
    thread.start()
    assert started.wait(60), "the served cell did not start"
    if "error" in ready:
        raise ready["error"]
    try:
        yield ServedCell(session, ready["urls"], loop)
    finally:
        loop.call_soon_threadsafe(session.controller.shutdown)
        thread.join(90)
        # a loop that is still running cannot be closed: say what did not stop instead
        assert not thread.is_alive(), (
            f"the served cell did not stop in 90 s (in {session.controller.state.label})"
        )
        loop.close()
