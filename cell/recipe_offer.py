"""What a served cell offers for orders: the recipes that compile for it and, where it takes approved versions
only (``orders.require_approved``), each recipe's approved versions (:mod:`cell.recipe_release`) and why one of
them cannot run here. Computed from the recipe files and the trace's release tables when asked, and kept until
one of them changes (the files' names, sizes and times; the number of stored versions and the last release
event; the files of the pinned models), so a version approved while the cell serves is offered at once.

Every order path reads it: the Lot page, the MES API, the PLC's orders (OPC UA, Modbus) and ``cell lot``.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from pathlib import Path

import sqlalchemy as sa
import structlog

from cell.recipe import RECIPES_DIR, list_recipes, load_recipe
from cell.trace import schema as ts

log = structlog.get_logger("cell.recipe_offer")


@dataclass(frozen=True)
class Offer:
    """The recipes an order may name, their approved versions (None: the recipe files as they are), and the
    approved versions that cannot run on this cell (``NAME@VERSION`` -> why)."""

    recipes: tuple[str, ...]
    approved: dict[str, tuple[int, ...]] | None = None
    unavailable: dict[str, str] = field(default_factory=dict)

    def offered(self) -> list[str]:
        """What the Lot page lists: each approved version that runs here (``NAME@VERSION``, newest first), or
        each recipe where the cell takes its recipe files."""
        if self.approved is None:
            return list(self.recipes)
        return [
            f"{r}@{v}"
            for r in self.recipes
            for v in sorted(self.approved.get(r, ()), reverse=True)
            if f"{r}@{v}" not in self.unavailable
        ]


def compiling_recipes(cfg, calibration, recipes_dir: Path = RECIPES_DIR) -> tuple[str, ...]:
    """The recipe files that load, validate and compile for this cell (a failure is logged with its reason)."""
    from cell.plan import plan_for_cell

    good = []
    for name in list_recipes(recipes_dir):
        try:
            plan_for_cell(load_recipe(name, recipes_dir=recipes_dir), cfg, calibration)
        except Exception as exc:  # noqa: BLE001 - any failure means: not offered here, with the reason logged
            log.warning("recipe_offer.recipe_not_qualified", recipe=name, reason=str(exc))
            continue
        good.append(name)
    return tuple(good)


def _stat(path: Path) -> tuple[int, int] | None:
    try:
        st = path.stat()
    except OSError:
        return None
    return st.st_mtime_ns, st.st_size


class RecipeOffer:
    """The cell's :class:`Offer`, recomputed only when the recipe files or the release tables changed. Safe to
    ask from any thread (the web servers' and the runner's)."""

    def __init__(
        self, cfg, cfg_path: Path, local_trace: Path | None, *, recipes_dir: Path = RECIPES_DIR
    ) -> None:
        from cell.assemble import load_calibration

        self.cfg = cfg
        self.calibration = load_calibration(cfg, cfg_path)
        self.local_trace = Path(local_trace) if local_trace is not None else None
        self.recipes_dir = Path(recipes_dir)
        self.require_approved = bool(cfg.orders.require_approved)
        self._lock = threading.Lock()
        self._key: tuple | None = None
        self._offer: Offer | None = None
        self._pins: tuple[Path, ...] = ()
        self._engine = None
        self.computed = 0  # how many times the offer was computed (not read from the cache)

    def _files_key(self) -> tuple:
        files = sorted(self.recipes_dir.glob("*.yaml")) if self.recipes_dir.is_dir() else []
        return tuple((p.name, _stat(p)) for p in files)

    def _release_key(self) -> tuple:
        """The number of stored versions and the last release event of this cell (rows are only ever added)."""
        from cell.trace.engine import make_engine, parse_target

        if self.local_trace is None or not self.local_trace.is_file():
            return (0, 0)
        if self._engine is None:  # kept: a pool, one connection per asking thread
            self._engine = make_engine(parse_target(self.local_trace), readonly=True, one_connection=False)
        rv, ev = ts.recipe_versions, ts.recipe_events
        with self._engine.connect() as conn, conn.begin():
            n = conn.execute(sa.select(sa.func.count()).where(rv.c.cell_id == self.cfg.name)).scalar()
            top = conn.execute(sa.select(sa.func.max(ev.c.id)).where(ev.c.cell_id == self.cfg.name)).scalar()
        return (int(n or 0), int(top or 0))

    def close(self) -> None:
        if self._engine is not None:
            self._engine.dispose()
            self._engine = None

    def current(self) -> Offer:
        """The offer now (cached until a recipe file, a stored version, a release event or a pinned model file
        changes)."""
        key = (self._files_key(), self._release_key() if self.require_approved else None)
        with self._lock:
            if (
                self._offer is not None
                and key == self._key[0]
                and tuple(_stat(p) for p in self._pins) == self._key[1]
            ):
                return self._offer
            offer, pins = self._compute()
            self._offer, self._pins = offer, pins
            self._key = (key, tuple(_stat(p) for p in pins))
            self.computed += 1
            log.info(
                "recipe_offer.computed",
                recipes=list(offer.recipes),
                offered=offer.offered(),
                unavailable=offer.unavailable,
            )
            return offer

    def _compute(self) -> tuple[Offer, tuple[Path, ...]]:
        files = compiling_recipes(self.cfg, self.calibration, self.recipes_dir)
        if not self.require_approved:
            return Offer(files), ()
        from cell.model_store import pin_refusal
        from cell.plan import plan_for_cell
        from cell.recipe_release import Stage, versions
        from cell.trace import open_reader

        found = []
        if self.local_trace is not None and self.local_trace.is_file():
            with open_reader(self.local_trace, self.cfg.name) as db:
                found = [v for v in versions(db) if v.stage is Stage.APPROVED]
        approved: dict[str, list[int]] = {}
        unavailable: dict[str, str] = {}
        pins = []
        for v in found:
            approved.setdefault(v.name, []).append(v.version)
            label = f"{v.name}@{v.version}"
            try:
                plan_for_cell(v.recipe(), self.cfg, self.calibration)
            except Exception as exc:  # noqa: BLE001 - any failure means: not offered here, with the reason
                unavailable[label] = f"does not compile for this cell: {exc}"
                continue
            if v.model_pin is not None:
                pins.append(Path(v.model_pin.file))
                why = pin_refusal(v.model_pin)  # checked again when a lot loads it
                if why is not None:
                    unavailable[label] = why
        names = tuple(sorted(set(files) | set(approved)))
        return Offer(names, {n: tuple(vs) for n, vs in approved.items()}, unavailable), tuple(pins)
