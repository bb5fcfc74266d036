"""The simulated operator: what a person at a simulated cell would do, done on the digital twin.

Only configs that ask for one have it (``simulation.operator: true``); a real cell's operator acts through the
console, the HMI or the ``cell`` commands. It exchanges full pallets, empties the reject bin, refills the hopper
and answers the cell's questions (is this slot occupied? is that part in the bin?) by looking at the twin, the
physical truth of a simulated cell. Every action it takes is recorded by the cell with source ``sim-operator``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import structlog

log = structlog.get_logger("cell.sim_operator")


class TwinOperator:
    """``twin``: the twin itself, or a callable returning it (a proxy of a served twin, reconnected on demand);
    while the twin is unreachable every action returns False / None and the cell keeps waiting."""

    def __init__(self, twin: Any | Callable[[], Any], *, refill_parts: int = 0) -> None:
        self._get = twin if callable(twin) and not hasattr(twin, "exchange_pallet") else (lambda: twin)
        self.refill_parts = refill_parts
        self.actions: list[str] = []

    def _twin(self):
        try:
            return self._get()
        except (OSError, EOFError) as exc:
            log.warning("sim_operator.twin_unreachable", error=str(exc))
            return None

    def _do(self, name: str, fn: Callable[[Any], Any]) -> Any:
        twin = self._twin()
        if twin is None:
            return None
        try:
            result = fn(twin)
        except (OSError, EOFError) as exc:
            log.warning("sim_operator.twin_unreachable", action=name, error=str(exc))
            return None
        self.actions.append(name)
        return result

    def exchange_pallet(self) -> bool:
        return bool(self._do("exchange_pallet", lambda t: t.exchange_pallet() or True))

    def change_washers(self, plan, hopper_parts: int) -> int | None:
        """A changeover: the hopper emptied and filled with the washers of ``plan`` (a RecipePlan); the number of
        washers taken out, or None (the twin unreachable)."""
        from cell.assemble import washer_geometry

        pitch = (plan.pallet_pitch_x_mm, plan.pallet_pitch_y_mm)
        return self._do(
            "change_washers", lambda t: t.change_washers(washer_geometry(plan.geometry), pitch, hopper_parts)
        )

    def empty_bin(self) -> bool:
        # the twin's washers stay "reject_bin": the bin's contents are counted, not its capacity
        return bool(self._do("empty_bin", lambda t: True))

    def refill_hopper(self) -> bool:
        if self.refill_parts <= 0:
            return False
        return bool(self._do("refill_hopper", lambda t: t.add_to_hopper(self.refill_parts) or True))

    def answer(self, question) -> bool | None:
        """Is the part where it was meant to go? Looked up on the twin."""
        if question.where == "slot":
            key = (question.pallet_id, *question.slot)
            return self._do("answer", lambda t: key in t.pallet_contents())
        return self._do("answer", lambda t: t.last_release() == "reject_bin")
