"""The trace schema: one SQLAlchemy Core model for both engines (SQLite on the cell, PostgreSQL on a plant server).

Schema 6 (Alembic revision :data:`HEAD`). Every row carries ``cell_id``, the cell config's ``name``, and every
key starts with it: lot, part, alarm, intent and pallet numbers are the cell's own, so many cells write into one
database without coordinating. Integer ids (steps, alarms, intents, ...) are given out by the writing cell as
``max + 1`` within its cell, which is what lets a cell's local spool and the server agree on them.

``sync_marks`` holds, per cell, the sequence number of the last spooled change the server has applied (the
idempotent key of the catch-up after an outage, see :mod:`cell.trace.sync`). ``meta`` keeps the schema version
as a number for old programs and for a clear refusal of a DB newer than this program.

History (migrations in ``cell/trace/migrations``): 1 lots, parts, steps, alarms, states; 2 the physical state (pallets,
slots, cell state, intents, operator actions); 3 cell ids in every key, sync marks, report indexes; 4 the
production images kept by the cell's image ring (``images``, :mod:`cell.image_ring`); 5 the controller's lease
of its cell (``leases``, :mod:`cell.cell_lock`); 6 the recipe versions and their qualifications and approvals
(``recipe_versions``, ``recipe_events``, :mod:`cell.recipe_release`); 7 the production orders of a served cell
(``orders``, :mod:`cell.orders`); 8 an order's approved recipe version and who cancelled it.
"""

from __future__ import annotations

import sqlalchemy as sa

from cell.trace_target import REVISIONS, SCHEMA_VERSION  # noqa: F401 - one fact, readable without SQLAlchemy

HEAD = REVISIONS[SCHEMA_VERSION]

metadata = sa.MetaData(
    naming_convention={
        "pk": "pk_%(table_name)s",
        "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
        "uq": "uq_%(table_name)s_%(column_0_name)s",
        "ck": "ck_%(table_name)s_%(constraint_name)s",
        "ix": "ix_%(table_name)s_%(column_0_name)s",
    }
)

Real = sa.Double  # epoch seconds need 53 bits: REAL on SQLite, DOUBLE PRECISION on PostgreSQL


def _cell() -> sa.Column:
    return sa.Column("cell_id", sa.Text, nullable=False)


meta = sa.Table(
    "meta",
    metadata,
    sa.Column("key", sa.Text, primary_key=True),
    sa.Column("value", sa.Text, nullable=False),
)

lots = sa.Table(
    "lots",
    metadata,
    _cell(),
    sa.Column("lot_id", sa.Text, nullable=False),
    sa.Column("recipe_name", sa.Text, nullable=False),
    sa.Column("recipe_digest", sa.Text, nullable=False),
    sa.Column("model_version", sa.Text),
    sa.Column("target_parts", sa.Integer),
    sa.Column("ideal_cycle_s", Real),
    sa.Column("t_started", Real, nullable=False),
    sa.Column("t_ended", Real),
    sa.Column("end_state", sa.Text),
    sa.PrimaryKeyConstraint("cell_id", "lot_id"),
)

#: The part's pick position columns, per keyword of ``TraceDB.new_part`` / ``update_part``.
PICK_COLUMNS: dict[str, tuple[str, ...]] = {
    "pick_px": ("pick_px_x", "pick_px_y"),
    "pick_feeder_mm": ("pick_feeder_x_mm", "pick_feeder_y_mm"),
    "pick_robot": (
        "pick_robot_x_mm",
        "pick_robot_y_mm",
        "pick_robot_z_mm",
        "pick_robot_yaw_deg",
        "pick_robot_pitch_deg",
        "pick_robot_roll_deg",
    ),
}

parts = sa.Table(
    "parts",
    metadata,
    _cell(),
    sa.Column("part_id", sa.Text, nullable=False),
    sa.Column("lot_id", sa.Text, nullable=False),
    sa.Column("n", sa.Integer, nullable=False),
    sa.Column("recipe_name", sa.Text, nullable=False),
    sa.Column("recipe_digest", sa.Text, nullable=False),
    sa.Column("model_version", sa.Text),
    sa.Column("feeder_image_ref", sa.Text),
    sa.Column("inspection_image_ref", sa.Text),
    *(sa.Column(name, Real) for names in PICK_COLUMNS.values() for name in names),
    sa.Column("orientation_label", sa.Text),
    sa.Column("orientation_score", Real),
    sa.Column("flips", sa.Integer, nullable=False, server_default="0"),
    sa.Column("feeder_moves", sa.Integer, nullable=False, server_default="0"),
    sa.Column("pick_attempts", sa.Integer, nullable=False, server_default="0"),
    sa.Column("teeth_json", sa.Text),
    sa.Column("verdict", sa.Text),
    sa.Column("defects_json", sa.Text),
    sa.Column("tooth_count", sa.Integer),
    sa.Column("pallet_id", sa.Text),
    sa.Column("slot_row", sa.Integer),
    sa.Column("slot_col", sa.Integer),
    sa.Column("reject_bin", sa.Text),
    sa.Column("status", sa.Text, nullable=False, server_default="new"),
    sa.Column("t_created", Real, nullable=False),
    sa.Column("t_updated", Real, nullable=False),
    sa.Column("t_done", Real),
    sa.PrimaryKeyConstraint("cell_id", "part_id"),
    sa.UniqueConstraint("cell_id", "lot_id", "n", name="uq_parts_lot_n"),
    sa.ForeignKeyConstraint(["cell_id", "lot_id"], ["lots.cell_id", "lots.lot_id"]),
    sa.CheckConstraint("verdict IS NULL OR verdict IN ('good', 'reject', 'lost', 'unknown')", name="verdict"),
)
# the time-bucketed reports (--since/--until, --group-by shift|day) select parts by creation time
sa.Index("ix_parts_cell_time", parts.c.cell_id, parts.c.t_created)
sa.Index("ix_parts_recipe", parts.c.recipe_name)

part_steps = sa.Table(
    "part_steps",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("part_id", sa.Text, nullable=False),
    sa.Column("step", sa.Text, nullable=False),
    sa.Column("t_start", Real, nullable=False),
    sa.Column("t_end", Real, nullable=False),
    sa.Column("ok", sa.Integer, nullable=False),
    sa.Column("detail", sa.Text),
    sa.PrimaryKeyConstraint("cell_id", "id"),
    sa.ForeignKeyConstraint(["cell_id", "part_id"], ["parts.cell_id", "parts.part_id"]),
)
sa.Index("ix_part_steps_part", part_steps.c.cell_id, part_steps.c.part_id)

alarms = sa.Table(
    "alarms",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("lot_id", sa.Text),
    sa.Column("part_id", sa.Text),
    sa.Column("code", sa.Text, nullable=False),
    sa.Column("category", sa.Text, nullable=False),
    sa.Column("message", sa.Text, nullable=False),
    sa.Column("t_raised", Real, nullable=False),
    sa.Column("t_cleared", Real),
    sa.PrimaryKeyConstraint("cell_id", "id"),
    sa.ForeignKeyConstraint(["cell_id", "lot_id"], ["lots.cell_id", "lots.lot_id"]),
)
sa.Index("ix_alarms_lot", alarms.c.cell_id, alarms.c.lot_id)

state_changes = sa.Table(
    "state_changes",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("lot_id", sa.Text),
    sa.Column("state", sa.Integer, nullable=False),
    sa.Column("state_name", sa.Text, nullable=False),
    sa.Column("step", sa.Text),
    sa.Column("t_enter", Real, nullable=False),
    sa.Column("duration_s", Real, nullable=False),
    sa.PrimaryKeyConstraint("cell_id", "id"),
    sa.ForeignKeyConstraint(["cell_id", "lot_id"], ["lots.cell_id", "lots.lot_id"]),
)
sa.Index("ix_state_changes_lot", state_changes.c.cell_id, state_changes.c.lot_id)

pallets = sa.Table(
    "pallets",
    metadata,
    _cell(),
    sa.Column("pallet_id", sa.Integer, nullable=False),
    sa.Column("rows", sa.Integer, nullable=False),
    sa.Column("cols", sa.Integer, nullable=False),
    sa.Column("t_loaded", Real, nullable=False),
    sa.Column("t_removed", Real),
    sa.PrimaryKeyConstraint("cell_id", "pallet_id"),
)

pallet_slots = sa.Table(
    "pallet_slots",
    metadata,
    _cell(),
    sa.Column("pallet_id", sa.Integer, nullable=False),
    sa.Column("slot_row", sa.Integer, nullable=False),
    sa.Column("slot_col", sa.Integer, nullable=False),
    sa.Column("part_id", sa.Text, nullable=False),
    sa.Column("state", sa.Text, nullable=False),
    sa.Column("t", Real, nullable=False),
    sa.PrimaryKeyConstraint("cell_id", "pallet_id", "slot_row", "slot_col"),
    sa.ForeignKeyConstraint(["cell_id", "pallet_id"], ["pallets.cell_id", "pallets.pallet_id"]),
    sa.CheckConstraint("state IN ('occupied', 'uncertain')", name="state"),
)

cell_state = sa.Table(
    "cell_state",
    metadata,
    _cell(),
    sa.Column("key", sa.Text, nullable=False),
    sa.Column("value", sa.Text),
    sa.PrimaryKeyConstraint("cell_id", "key"),
)

intents = sa.Table(
    "intents",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("lot_id", sa.Text, nullable=False),
    sa.Column("part_id", sa.Text, nullable=False),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("pallet_id", sa.Integer),
    sa.Column("slot_row", sa.Integer),
    sa.Column("slot_col", sa.Integer),
    sa.Column("detail", sa.Text),
    sa.Column("t_intent", Real, nullable=False),
    sa.Column("t_done", Real),
    sa.Column("outcome", sa.Text),
    sa.PrimaryKeyConstraint("cell_id", "id"),
    sa.ForeignKeyConstraint(["cell_id", "lot_id"], ["lots.cell_id", "lots.lot_id"]),
    sa.CheckConstraint("kind IN ('pick', 'place', 'reject')", name="kind"),
)
sa.Index("ix_intents_open", intents.c.cell_id, intents.c.t_done)

operator_actions = sa.Table(
    "operator_actions",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("action", sa.Text, nullable=False),
    sa.Column("detail", sa.Text),
    sa.Column("source", sa.Text, nullable=False),
    sa.Column("lot_id", sa.Text),
    sa.Column("t", Real, nullable=False),
    sa.PrimaryKeyConstraint("cell_id", "id"),
)

#: Production images (schema 4): reject close-ups and sampled feeder frames in the cell's image ring. ``path``
#: and ``overlay_path`` are relative to the ring's folder; ``t_evicted`` is set when the ring deleted the files
#: to stay within its size. A reject's ``path`` is also its part's ``inspection_image_ref``; a feeder frame's
#: ``frame_ref`` is the ``feeder_image_ref`` of the parts picked from it.
images = sa.Table(
    "images",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("lot_id", sa.Text),
    sa.Column("part_id", sa.Text),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("frame_ref", sa.Text),
    sa.Column("path", sa.Text, nullable=False),
    sa.Column("overlay_path", sa.Text),
    sa.Column("bytes", sa.Integer, nullable=False),
    sa.Column("t", Real, nullable=False),
    sa.Column("t_evicted", Real),
    sa.PrimaryKeyConstraint("cell_id", "id"),
    sa.UniqueConstraint("cell_id", "path", name="uq_images_path"),
    sa.ForeignKeyConstraint(["cell_id", "lot_id"], ["lots.cell_id", "lots.lot_id"]),
    sa.CheckConstraint("kind IN ('reject_closeup', 'feeder')", name="kind"),
)
sa.Index("ix_images_lot", images.c.cell_id, images.c.lot_id)

sync_marks = sa.Table(
    "sync_marks",
    metadata,
    sa.Column("cell_id", sa.Text, primary_key=True),
    sa.Column("last_seq", sa.BigInteger, nullable=False),
    sa.Column("t", Real, nullable=False),
)

#: The controller that holds each cell (schema 5): written by :mod:`cell.cell_lock` beside its OS lock (and on a
#: server beside its advisory lock), the heartbeat renewed while it runs. Not part of the cell's trace: it is
#: neither spooled nor copied (a process's hold, not a record of production).
leases = sa.Table(
    "leases",
    metadata,
    sa.Column("cell_id", sa.Text, primary_key=True),
    sa.Column("pid", sa.Integer, nullable=False),
    sa.Column("host", sa.Text, nullable=False),
    sa.Column("what", sa.Text, nullable=False),
    sa.Column("t_since", Real, nullable=False),
    sa.Column("t_heartbeat", Real, nullable=False),
)

#: Every version of a recipe the cell was given (schema 6, :mod:`cell.recipe_release`): the validated recipe's
#: canonical YAML, so an old version stays readable after its file changed. ``digest`` is the recipe digest the
#: parts and lots of that version carry; ``version`` counts from 1 per recipe name.
recipe_versions = sa.Table(
    "recipe_versions",
    metadata,
    _cell(),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("version", sa.Integer, nullable=False),
    sa.Column("digest", sa.Text, nullable=False),
    sa.Column("yaml", sa.Text, nullable=False),
    sa.Column("created_by", sa.Text, nullable=False),
    sa.Column("t_created", Real, nullable=False),
    sa.PrimaryKeyConstraint("cell_id", "name", "version"),
    sa.UniqueConstraint("cell_id", "name", "digest", name="uq_recipe_versions_digest"),
)

#: What happened to a recipe version (schema 6): a qualification run (``passed`` 1 or 0, ``detail`` its summary
#: as JSON) or an engineer's approval, with who (``by``) and when (``t``). Rows are only ever added.
recipe_events = sa.Table(
    "recipe_events",
    metadata,
    _cell(),
    sa.Column("id", sa.Integer, nullable=False),
    sa.Column("name", sa.Text, nullable=False),
    sa.Column("version", sa.Integer, nullable=False),
    sa.Column("kind", sa.Text, nullable=False),
    sa.Column("passed", sa.Integer),
    sa.Column("by", sa.Text, nullable=False),
    sa.Column("t", Real, nullable=False),
    sa.Column("detail", sa.Text),
    sa.PrimaryKeyConstraint("cell_id", "id"),
    sa.ForeignKeyConstraint(
        ["cell_id", "name", "version"],
        ["recipe_versions.cell_id", "recipe_versions.name", "recipe_versions.version"],
    ),
    sa.CheckConstraint("kind IN ('qualification', 'approval')", name="kind"),
)
sa.Index("ix_recipe_events_version", recipe_events.c.cell_id, recipe_events.c.name, recipe_events.c.version)

#: The production orders of a served cell (schema 7; 8 their recipe versions and cancellations), written by :mod:`cell.orders`: who asked for which lot of
#: which recipe, and what became of it. Kept in the cell's own file beside the lease (not spooled).
orders = sa.Table(
    "orders",
    metadata,
    _cell(),
    sa.Column("order_id", sa.Integer, nullable=False),
    sa.Column("lot_id", sa.Text, nullable=False),
    sa.Column("recipe", sa.Text, nullable=False),
    sa.Column("quantity", sa.Integer, nullable=False),
    sa.Column("due_t", Real),
    sa.Column("note", sa.Text, nullable=False, server_default=""),
    sa.Column("source", sa.Text, nullable=False),
    sa.Column("state", sa.Text, nullable=False),  # queued | running | complete | refused | cancelled
    sa.Column("reason", sa.Text),
    sa.Column("t_created", Real, nullable=False),
    sa.Column("t_started", Real),
    sa.Column("t_ended", Real),
    sa.Column("changeover_s", Real),
    sa.Column("recipe_version", sa.Integer),  # schema 8: the approved version ordered (None: the file)
    sa.Column("cancelled_by", sa.Text),  # schema 8: who cancelled it
    sa.PrimaryKeyConstraint("cell_id", "order_id"),
)

#: The tables of schema 3, as migration 0003 rebuilds them (schema 4 only adds ``images``, 5 ``leases``, 6 the
#: recipe tables, 7 ``orders``).
SCHEMA_3_CELL_TABLES: tuple[sa.Table, ...] = (
    lots,
    parts,
    part_steps,
    alarms,
    state_changes,
    pallets,
    pallet_slots,
    cell_state,
    intents,
    operator_actions,
)
#: Tables that hold a cell's trace, parents before children (copy and delete orders follow it).
CELL_TABLES: tuple[sa.Table, ...] = (*SCHEMA_3_CELL_TABLES, images)

#: The local spool's outbox (SQLite only, never on the server): one row per change not yet on the server.
spool_metadata = sa.MetaData()
outbox = sa.Table(
    "outbox",
    spool_metadata,
    sa.Column("seq", sa.Integer, primary_key=True, autoincrement=True),
    sa.Column("change", sa.Text, nullable=False),
)
spool_state = sa.Table(
    "spool_state",
    spool_metadata,
    sa.Column("key", sa.Text, primary_key=True),
    sa.Column("value", sa.Text, nullable=False),
)
