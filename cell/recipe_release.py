"""Recipe release: every version of a recipe, its qualifications and its approval, kept in the trace DB; a
version is production-ready only when its last qualification passed and an engineer approved it.

A version is one recipe digest under one name (numbered from 1): saving a changed recipe, approved or not,
makes a new version, and the old ones stay readable (their canonical YAML is stored) with the lots that ran
them. Who approved and when is a row of ``recipe_events``, as is every qualification run (``cell recipe
qualify --db``, the HMI's Recipes area), passed or failed. The stage of a version is :data:`STAGE_RULES`, read
top to bottom (``cell recipe status --rules`` prints it); :func:`approval_refusal` says why a version may not be
approved yet.

A qualification run with an orientation model records that model's file and sha256 (:class:`ModelPin`); the
approval keeps the pin of the qualification it approves, and a lot of the version runs with that model
(``cell.model_store.obtain_model``), whatever the cell config names.

The operator's lot selection reads :func:`approved_versions`.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from pathlib import Path
from typing import Any

import sqlalchemy as sa
import structlog

from cell.errors import InputError
from cell.recipe import Recipe, parse_yaml, validate_recipe
from cell.trace import TraceDB
from cell.trace import schema as ts

log = structlog.get_logger("cell.recipe_release")


class Stage(StrEnum):
    DRAFT = "draft"
    FAILED = "failed qualification"
    QUALIFIED = "qualified"
    APPROVED = "approved"


class ReleaseRefused(Exception):
    """An approval the release rules do not allow (not qualified, already approved): nothing was written."""


@dataclass(frozen=True)
class ModelPin:
    """The orientation model a qualification ran with: its file (absolute) and the file's sha256."""

    file: str
    sha256: str

    @classmethod
    def of(cls, path: Path) -> ModelPin:
        from vision.orientation import file_sha256

        p = Path(path).resolve()
        if not p.is_file():
            raise InputError(str(path), "no such model file")
        return cls(str(p), file_sha256(p))

    @classmethod
    def from_detail(cls, detail: dict) -> ModelPin | None:
        pin = detail.get("model_pin")
        return cls(pin["file"], pin["sha256"]) if pin else None

    def to_dict(self) -> dict[str, str]:
        return {"file": self.file, "sha256": self.sha256}


@dataclass(frozen=True)
class RecipeEvent:
    kind: str  # "qualification" | "approval"
    passed: bool | None  # a qualification's outcome; None for an approval
    by: str
    t: float
    detail: dict[str, Any]


@dataclass(frozen=True)
class RecipeVersion:
    name: str
    version: int
    digest: str
    yaml: str
    created_by: str
    t_created: float
    events: tuple[RecipeEvent, ...] = ()
    lots: tuple[str, ...] = ()  # the lots that ran this version (same name and digest), in start order

    @property
    def approval(self) -> RecipeEvent | None:
        return next((e for e in self.events if e.kind == "approval"), None)

    @property
    def last_qualification(self) -> RecipeEvent | None:
        return next((e for e in reversed(self.events) if e.kind == "qualification"), None)

    @property
    def model_pin(self) -> ModelPin | None:
        """The model the approval pinned (the one its qualification ran with); None: the cell's own model."""
        a = self.approval
        return ModelPin.from_detail(a.detail) if a is not None else None

    @property
    def stage(self) -> Stage:
        return next(stage for _, holds, stage in STAGE_RULES if holds(self))

    @property
    def label(self) -> str:
        return f"{self.name} v{self.version}"

    def recipe(self) -> Recipe:
        """The validated recipe of this version (from its stored YAML, whatever its file says today)."""
        where = f"trace DB recipe {self.label}"
        return validate_recipe(parse_yaml(self.yaml, where), where)


def _qualified(v: RecipeVersion) -> bool:
    q = v.last_qualification
    return q is not None and bool(q.passed)


#: The stage of a version: the first row whose condition holds. Data, printed by ``cell recipe status --rules``.
STAGE_RULES: tuple[tuple[str, Callable[[RecipeVersion], bool], Stage], ...] = (
    (
        "an engineer approved it (its last qualification had passed)",
        lambda v: v.approval is not None,
        Stage.APPROVED,
    ),
    ("its last qualification passed", _qualified, Stage.QUALIFIED),
    ("its last qualification failed", lambda v: v.last_qualification is not None, Stage.FAILED),
    ("it was never qualified", lambda v: True, Stage.DRAFT),
)


def format_rules() -> str:
    return "\n".join(f"{i}  {text} -> {stage.value}" for i, (text, _, stage) in enumerate(STAGE_RULES))


def approval_refusal(v: RecipeVersion) -> str | None:
    """Why ``v`` may not be approved now, in the engineer's words; None when it may."""
    stage = v.stage
    if stage is Stage.APPROVED:
        a = v.approval
        return f"{v.label} is already approved (by {a.by} at {_clock(a.t)})"
    if stage is Stage.DRAFT:
        return f"{v.label} was never qualified: run the qualification on sample images first"
    if stage is Stage.FAILED:
        q = v.last_qualification
        why = "; ".join(q.detail.get("failures", [])[:3]) or "see its table"
        return f"{v.label} did not qualify ({q.detail.get('summary', 'failed')}): {why}"
    return None


def _clock(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))


# --- reading ----------------------------------------------------------------------------------------------


def versions(db: TraceDB, name: str | None = None) -> list[RecipeVersion]:
    """Every version (of ``name``, or of every recipe), by name then version, with events and lots."""
    rv, ev = ts.recipe_versions, ts.recipe_events
    conds = [rv.c.cell_id == db.cell_id] + ([rv.c.name == name] if name is not None else [])
    with db.reading() as conn:
        rows = list(conn.execute(sa.select(rv).where(*conds).order_by(rv.c.name, rv.c.version)).mappings())
        econds = [ev.c.cell_id == db.cell_id] + ([ev.c.name == name] if name is not None else [])
        events: dict[tuple[str, int], list[RecipeEvent]] = {}
        for e in conn.execute(sa.select(ev).where(*econds).order_by(ev.c.id)).mappings():
            events.setdefault((e["name"], e["version"]), []).append(
                RecipeEvent(
                    e["kind"],
                    None if e["passed"] is None else bool(e["passed"]),
                    e["by"],
                    e["t"],
                    json.loads(e["detail"]) if e["detail"] else {},
                )
            )
    lots: dict[tuple[str, str], list[str]] = {}
    for lot in db.lots():
        lots.setdefault((lot.recipe_name, lot.recipe_digest), []).append(lot.lot_id)
    return [
        RecipeVersion(
            r["name"],
            r["version"],
            r["digest"],
            r["yaml"],
            r["created_by"],
            r["t_created"],
            tuple(events.get((r["name"], r["version"]), ())),
            tuple(lots.get((r["name"], r["digest"]), ())),
        )
        for r in rows
    ]


def version_of(db: TraceDB, recipe: Recipe) -> RecipeVersion | None:
    """The stored version of this recipe (its name and digest), or None if it was never registered."""
    return next((v for v in versions(db, recipe.name) if v.digest == recipe.digest), None)


def approved_versions(db: TraceDB, name: str) -> list[RecipeVersion]:
    """The versions of recipe ``name`` that are production-ready (qualified and approved), oldest first: what an
    operator may start a lot of. ``v.recipe()`` is the validated recipe of each."""
    return [v for v in versions(db, name) if v.stage is Stage.APPROVED]


def unregistered_lots(db: TraceDB, name: str) -> list[str]:
    """Lots of recipe ``name`` that ran a digest no stored version has (recipes run before they were registered)."""
    known = {v.digest for v in versions(db, name)}
    return [lot.lot_id for lot in db.lots() if lot.recipe_name == name and lot.recipe_digest not in known]


# --- writing ----------------------------------------------------------------------------------------------


def _register(conn: sa.Connection, db: TraceDB, recipe: Recipe, by: str, t: float) -> tuple[int, bool]:
    rv = ts.recipe_versions
    mine = (rv.c.cell_id == db.cell_id, rv.c.name == recipe.name)
    found = conn.execute(sa.select(rv.c.version).where(*mine, rv.c.digest == recipe.digest)).scalar()
    if found is not None:
        return int(found), False
    n = int(conn.execute(sa.select(sa.func.coalesce(sa.func.max(rv.c.version), 0) + 1).where(*mine)).scalar())
    conn.execute(
        rv.insert().values(
            cell_id=db.cell_id,
            name=recipe.name,
            version=n,
            digest=recipe.digest,
            yaml=recipe.to_yaml(),
            created_by=by,
            t_created=t,
        )
    )
    return n, True


def _event(conn: sa.Connection, db: TraceDB, name: str, version: int, kind: str, **values: Any) -> None:
    ev = ts.recipe_events
    n = conn.execute(
        sa.select(sa.func.coalesce(sa.func.max(ev.c.id), 0) + 1).where(ev.c.cell_id == db.cell_id)
    )
    conn.execute(
        ev.insert().values(
            cell_id=db.cell_id, id=int(n.scalar()), name=name, version=version, kind=kind, **values
        )
    )


def register(db: TraceDB, recipe: Recipe, *, by: str, t: float | None = None) -> RecipeVersion:
    """The version of ``recipe`` (validated), stored as a new one if its digest is new for its name."""
    t = time.time() if t is None else t
    with db.writing() as conn:
        n, new = _register(conn, db, recipe, by, t)
    if new:
        log.info("recipe.version_added", recipe=recipe.name, version=n, digest=recipe.digest[:16], by=by)
    return next(v for v in versions(db, recipe.name) if v.version == n)


def summarise(qualification, model_pin: ModelPin | None = None) -> dict[str, Any]:
    """What a qualification run (:class:`cell.qualify.Qualification`) leaves in the trace: the counts, the failing
    images and why, the vision digest and model it ran with (``model_pin``: that model's file and sha256)."""
    n, failed = len(qualification.results), qualification.failed
    return {
        "summary": f"{n - len(failed)} of {n} images pass",
        "images": n,
        "failures": [f"{r.kind} image {r.image}: {'; '.join(r.failures)}" for r in failed],
        "rows": [
            {"kind": r.kind, "image": r.image, "passed": r.passed, "failures": r.failures}
            for r in qualification.results
        ],
        "vision_digest": qualification.vision_digest,
        "model": qualification.model,
        "model_pin": model_pin.to_dict() if model_pin is not None else None,
    }


def record_qualification(
    db: TraceDB,
    recipe: Recipe,
    qualification,
    *,
    by: str,
    t: float | None = None,
    model_pin: ModelPin | None = None,
) -> RecipeVersion:
    """Store a qualification run of ``recipe`` (registering its version if new): one transaction.
    ``model_pin``: the orientation model file it ran with (loaded with that sha256)."""
    t = time.time() if t is None else t
    detail = summarise(qualification, model_pin)
    passed = qualification.passed and detail["images"] > 0
    with db.writing() as conn:
        n, _ = _register(conn, db, recipe, by, t)
        _event(
            conn,
            db,
            recipe.name,
            n,
            "qualification",
            passed=int(passed),
            by=by,
            t=t,
            detail=json.dumps(detail),
        )
    log.info(
        "recipe.qualification", recipe=recipe.name, version=n, passed=passed, by=by, result=detail["summary"]
    )
    return next(v for v in versions(db, recipe.name) if v.version == n)


def approve(db: TraceDB, name: str, version: int, *, by: str, t: float | None = None) -> RecipeVersion:
    """Approve version ``version`` of recipe ``name`` for production; :class:`ReleaseRefused` (nothing written)
    when :func:`approval_refusal` says no."""
    t = time.time() if t is None else t
    with db.writing():
        found = next((v for v in versions(db, name) if v.version == version), None)
        if found is None:
            known = ", ".join(f"v{v.version}" for v in versions(db, name)) or "none"
            raise ReleaseRefused(
                f"recipe {name} has no version {version} in the trace DB (versions: {known})"
            )
        reason = approval_refusal(found)
        if reason is not None:
            raise ReleaseRefused(reason)
        with db.writing() as conn:
            q = found.last_qualification
            detail = {"qualified_at": q.t, "model_pin": q.detail.get("model_pin")}
            _event(conn, db, name, version, "approval", by=by, t=t, detail=json.dumps(detail))
    log.info("recipe.approved", recipe=name, version=version, digest=found.digest[:16], by=by)
    return next(v for v in versions(db, name) if v.version == version)
