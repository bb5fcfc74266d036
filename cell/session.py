"""A production session: one cell config, one recipe, one lot, one traceability database, and its run policy
(when an unattended run ends)."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
from dataclasses import dataclass
from pathlib import Path

from cell import assemble
from cell.config import CellConfig
from cell.core.packml import State
from cell.image_ring import ImageRing
from cell.model_store import obtain_model
from cell.plan import RecipePlan, plan_for_cell
from cell.recipe import Recipe
from cell.report.production import build_report
from cell.runner import CellController
from cell.sim.operator import TwinOperator
from cell.trace import TraceWriteFailed, TraceWriter, resolve
from cell.vision_stack import VisionStack

#: An unattended run also ends where the cell waits for an operator nobody provides (Held).
UNATTENDED_EXIT_STATES = frozenset({State.COMPLETE, State.ABORTED, State.STOPPED, State.HELD})


def refills_hopper(controller) -> bool:
    """Whether a simulated operator refills the hopper of ``controller``'s cell."""
    return getattr(controller.operator, "refill_parts", 0) > 0


def end_when_starved(controller) -> None:
    """End ``controller``'s run when the unit is Suspended with HOPPER_EMPTY: unattended, with nobody to refill
    the hopper, it would otherwise probe an empty hopper forever. The lot closes as suspended."""

    def on_state(_old, new, _t, _duration_s) -> None:
        if new == State.SUSPENDED and controller.active_alarm == "HOPPER_EMPTY":
            controller.shutdown()

    controller.machine.add_listener(on_state)


@dataclass
class Session:
    cfg: CellConfig
    recipe: Recipe
    plan: RecipePlan
    db_path: Path
    lot_id: str
    controller: CellController
    trace: TraceWriter
    sim: assemble.SimCell | None
    injector: object | None = None  # sim_adapters.inproc.PlanInjector of a fault plan (simulated cells)

    async def run(
        self, exit_states: frozenset[State] = frozenset({State.COMPLETE}), *, autostart: bool = True
    ) -> State:
        """Run until the unit rests in one of ``exit_states`` (an unattended run also ends in Aborted or
        Stopped: nobody is there to clear it). The lot is closed with the state the unit ended in."""
        final = None
        try:
            final = await self.controller.run(exit_states=exit_states, autostart=autostart)
            return final
        finally:
            with contextlib.suppress(Exception):  # closing the lot must not hide the run's outcome
                self.controller.end_lot((final or self.controller.state).label.lower())
            for dev in self.controller.raw_devices.all():
                close = getattr(dev, "close", None)
                if close is not None:
                    with contextlib.suppress(Exception):  # closing must not hide the run's outcome
                        await close()
            self.controller.images.close()  # the images still queued are written and traced
            try:
                self.trace.close()  # every queued write committed (a failed one is raised here)
            except (
                TraceWriteFailed
            ) as exc:  # the storage still refuses: the restart reconciles what is missing
                if not any(code == "TRACE_WRITE_FAILED" for code, _ in self.controller.alarms):
                    print(f"alarm TRACE_WRITE_FAILED: {exc}", file=sys.stderr)

    async def run_unattended(self, *, autostart: bool = True) -> State:
        """Run with nobody at the cell: until Complete, Aborted, Stopped or Held, or Suspended on an empty
        hopper that no simulated operator refills."""
        if not refills_hopper(self.controller):
            end_when_starved(self.controller)
        return await self.run(exit_states=UNATTENDED_EXIT_STATES, autostart=autostart)

    def close(self) -> None:
        """Release what the session holds without running (the trace's queued writes are committed)."""
        self.controller.images.close()
        self.trace.close()

    def report(self):
        """The lot's report from the cell's own file (its spool on a server: complete even while it is away)."""
        return build_report(self.db_path, self.lot_id, cell=self.cfg.name)


def open_session(
    cfg: CellConfig,
    cfg_path: Path,
    recipe: Recipe,
    *,
    db_path: str | Path | None,
    lot_id: str,
    parts: int,
    seed: int | None = None,
    hopper_parts: int | None = None,
    time_scale: float | None = None,
    on_progress=None,
    lookahead: bool = True,
    trace_sync: str = "NORMAL",
    resume: bool = False,
    faults=None,
    model=None,
    release=None,
) -> Session:
    """``faults``: a ``sim_adapters.fault_plan.FaultPlan`` applied to the in-process simulated devices;
    ``model``: the ``(model, version)`` :func:`obtain_model` gave for this cell and recipe (many short
    sessions, e.g. the fault matrix's rows, load it once); ``release``: the approved recipe version the lot
    runs (``recipe`` is its recipe), whose pinned model :func:`obtain_model` takes."""
    calibration = assemble.load_calibration(cfg, cfg_path)
    plan = plan_for_cell(recipe, cfg, calibration)  # compiled once: everything below reads it
    model, model_version = model or obtain_model(cfg, cfg_path, plan, calibration, release=release)
    vision = VisionStack(plan, model, calibration)
    sim = None
    operator = None
    device_time_scale = None
    injector = None
    if faults is not None and not cfg.all_simulated:
        from cell.errors import InputError

        raise InputError(
            "--faults", "a fault plan runs on a simulated cell (cell run --sim, cell sim lot|serve)"
        )
    if cfg.all_simulated:
        sim = assemble.build_sim_cell(
            cfg, plan, calibration, seed=seed, hopper_parts=hopper_parts, time_scale=time_scale
        )
        devices = sim.devices
        if faults is not None:
            from sim_adapters.inproc import PlanInjector

            injector = PlanInjector(faults, devices, sim.twin)
        if cfg.simulation.operator:
            operator = TwinOperator(sim.twin, refill_parts=cfg.simulation.refill_parts)
    else:
        from cell.sim.wire_cell import served_time_scale, served_twin_operator

        devices = assemble.build_real_devices(cfg)
        operator = served_twin_operator(cfg)  # None unless a simulated twin is served for this cell
        device_time_scale = served_time_scale(cfg)  # likewise: a real cell waits in real time
    where = resolve(db_path, cell_id=cfg.name, trace_cfg=cfg.trace)
    # Written by a writer thread, WAL + synchronous=NORMAL: a crash or power cut can lose the last queued
    # writes of a part, which the restart reconciles (a washer in the gripper is found and re-traced). On a
    # plant server the file is the cell's spool, forwarded to the server.
    trace = where.writer(synchronous=trace_sync)
    db_path = where.local_path
    controller = assemble.build_controller(
        devices,
        vision,
        plan,
        cfg,
        trace,
        lot_id=lot_id,
        parts=parts,
        model_version=model_version,
        on_progress=on_progress,
        operator=operator,
        resume=resume,
        images=ImageRing.from_config(cfg.images, cfg_path, trace, lot_id),
    )
    if injector is not None:
        controller.on_step = injector.step_entered
    if not lookahead:
        controller.settings = dataclasses.replace(controller.settings, lookahead=False)
    if device_time_scale is not None:
        controller.settings = dataclasses.replace(controller.settings, device_time_scale=device_time_scale)
    return Session(cfg, recipe, plan, db_path, lot_id, controller, trace, sim, injector)
