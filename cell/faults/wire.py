"""Rows of the fault matrix over the real adapters against the wire simulators (``cell faults matrix --wire``).

Each row gets its own simulators: the row's plan is written to a file, :class:`cell.sim.wire_cell.WireSim` serves a
fresh twin and starts one simulator process per device with ``--faults FILE`` (each fires its own rows, see
``sim_adapters.wire_faults``), the cell runs its small lot over the real adapters with the same operator as
the in-process rows (:func:`cell.faults.inproc.drive_row`), and everything is stopped before the next row.
The twin lives in this process, so twin == DB is checked exactly as in-process.

The wire knows less than the in-process devices about when its fault fired: the operator notes the state the
unit rested in after it left Execute (or, before it ever ran, once a simulator reports a fired fault), and
takes the fault's cause as gone ``duration_s`` (the plan's) after that. The rows' ``fired`` count is what the simulators report on their control channels at the end.

The fake GigE cameras need their own IP addresses: run as root, ``cell faults matrix --wire`` re-executes
itself in a private network namespace (as ``cell sim lot`` does).
"""

from __future__ import annotations

import json
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from cell.core.packml import State
from cell.faults.inproc import CellFiles, cell_files, drive_row, open_row_session, outcome_of, prepare_twin
from cell.faults.matrix import Outcome, Row

WIRE_CONFIG = "sim-wire"
#: the simulators' knob that reports their plan status (``fault_plan`` in the reply)
STATUS_KNOB = {
    "feeder": {"cmd": "status"},
    "robot": {"cmd": "status"},
    "io": "state",
    "feeder_camera": "stats",
    "inspection_camera": "stats",
}


def wire_files(recipe: str = "ka-real") -> CellFiles:
    return cell_files(WIRE_CONFIG, recipe)


def run_row_wire(row: Row, files: CellFiles, *, seed: int = 7, timeout_s: float = 60.0) -> Outcome:
    """One row over the real adapters against fresh wire simulators; ``files`` from :func:`wire_files`."""
    from cell.sim.wire_cell import WireSim

    cfg, cfg_path, recipe, _model = files
    t0 = time.perf_counter()
    plan = row.plan(wire=True)
    duration_s = max((f.duration_s for f in plan.faults if f.row.lasting), default=0.0)
    with tempfile.TemporaryDirectory(prefix="fault-matrix-wire-") as tmp:
        plan_path = Path(tmp) / "plan.json"  # JSON is YAML
        plan_path.write_text(json.dumps(plan.to_dict()))
        db_path = Path(tmp) / "cell.db"
        # the row's own twin socket: nothing another run left at the config's path is in the way
        cfg = cfg.model_copy(
            update={
                "simulation": cfg.simulation.model_copy(update={"twin_socket": str(Path(tmp) / "twin.sock")})
            }
        )
        sim = WireSim(
            cfg,
            cfg_path,
            recipe,
            seed=seed,
            hopper_parts=40,
            time_scale=0.0,
            log_dir=Path(tmp) / "logs",
            faults=plan_path,
        )
        sim.start()
        try:
            prepare_twin(sim.twin, row, files)
            s = open_row_session(replace(files, cfg=cfg), db_path, seed=seed)
            seen: dict[str, float] = {"asked": 0.0}

            def fired() -> bool:
                """The fault took effect: the unit left Execute and rests, or it rests before it ever ran
                and a simulator says its fault fired (a door open at the start keeps the lot from starting)."""
                now = time.monotonic()
                if s.controller.state == State.EXECUTE:
                    seen["executing"] = now
                    return False
                if "at" not in seen and "executing" not in seen:
                    if now - seen["asked"] < 0.2:  # the control channels are asked a few times a second
                        return False
                    seen["asked"] = now
                    if not fired_count(sim):
                        return False
                seen.setdefault("at", now)
                return True

            def settled() -> bool:
                return time.monotonic() - seen.get("at", time.monotonic()) >= duration_s + 0.05

            drive = drive_row(s, fired=fired, settled=settled, timeout_s=timeout_s)
            n_fired = fired_count(sim)
            return outcome_of(drive, sim.twin, db_path, fired=n_fired, t0=t0)
        finally:
            sim.stop()


def fired_count(sim) -> int:
    """How many faults the simulators say fired (each reports its own rows)."""
    total = 0
    for device, knob in STATUS_KNOB.items():
        try:
            reply = sim.control(device, knob)
        except Exception:  # noqa: BLE001 - a simulator that died (a killed row) reports nothing
            continue
        total += int((reply.get("fault_plan") or {}).get("fired", 0))
    return total
