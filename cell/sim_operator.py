"""Simulated operators and the unattended end of a starved run, attached to a controller from outside.

They watch the unit's PackML state (``PackMLMachine.add_listener``) and the controller's alarms, as a person
at the cell would watch the light tower and the HMI; the controller does not know they exist.

* :func:`attach_hopper_refill`: on ``HOPPER_EMPTY`` (the unit Suspended, starved) pour washers into the
  digital twin's hopper; the controller's starved probe then finds them and unsuspends. Only for configs
  that ask for it (``simulation.hopper_refill_parts`` > 0).
* :func:`end_when_starved`: an unattended run with nobody to refill the hopper ends as soon as the unit is
  Suspended with ``HOPPER_EMPTY`` instead of probing an empty hopper forever.
"""

from __future__ import annotations

from typing import Any

import structlog

from cell.packml import State

log = structlog.get_logger("cell.sim_operator")

HOPPER_EMPTY = "HOPPER_EMPTY"


def _starved(controller: Any, new: State) -> bool:
    return new == State.SUSPENDED and bool(controller.alarms) and controller.alarms[-1][0] == HOPPER_EMPTY


def attach_hopper_refill(controller: Any, twin: Any, parts: int) -> None:
    """Refill ``twin``'s hopper with ``parts`` washers whenever ``controller`` is starved."""
    if parts <= 0:
        raise ValueError(f"hopper refill of {parts} washers: must be > 0")

    def on_state(_old: State, new: State, _t: float, _duration_s: float) -> None:
        if _starved(controller, new):
            twin.add_to_hopper(parts)
            log.info("sim_operator.hopper_refilled", parts=parts, lot=controller.settings.lot_id)

    controller.machine.add_listener(on_state)


def end_when_starved(controller: Any) -> None:
    """End ``controller``'s run (``shutdown``) when it is Suspended with ``HOPPER_EMPTY``."""

    def on_state(_old: State, new: State, _t: float, _duration_s: float) -> None:
        if _starved(controller, new):
            log.warning("cell.starved_unattended", lot=controller.settings.lot_id)
            controller.shutdown()

    controller.machine.add_listener(on_state)
