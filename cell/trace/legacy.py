"""The trace schema as it was before the shared model: schema 1 and 2, SQLite DDL kept as history.

The first two migrations (``cell/trace/migrations/versions/0001_*``, ``0002_*``) run this DDL, which is plain enough
for both SQLite and PostgreSQL; files made by the cell before schema 3 hold exactly these tables. Never edit it:
a change of the schema is a new migration.
"""

SCHEMA_1 = """
CREATE TABLE meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE lots (
    lot_id TEXT PRIMARY KEY,
    recipe_name TEXT NOT NULL,
    recipe_digest TEXT NOT NULL,
    model_version TEXT,
    target_parts INTEGER,
    ideal_cycle_s REAL,
    t_started REAL NOT NULL,
    t_ended REAL,
    end_state TEXT
);
CREATE TABLE parts (
    part_id TEXT PRIMARY KEY,
    lot_id TEXT NOT NULL REFERENCES lots(lot_id),
    n INTEGER NOT NULL,
    recipe_name TEXT NOT NULL,
    recipe_digest TEXT NOT NULL,
    model_version TEXT,
    feeder_image_ref TEXT,
    inspection_image_ref TEXT,
    pick_px_x REAL, pick_px_y REAL,
    pick_feeder_x_mm REAL, pick_feeder_y_mm REAL,
    pick_robot_x_mm REAL, pick_robot_y_mm REAL, pick_robot_z_mm REAL,
    pick_robot_yaw_deg REAL, pick_robot_pitch_deg REAL, pick_robot_roll_deg REAL,
    orientation_label TEXT,
    orientation_score REAL,
    flips INTEGER NOT NULL DEFAULT 0,
    feeder_moves INTEGER NOT NULL DEFAULT 0,
    pick_attempts INTEGER NOT NULL DEFAULT 0,
    teeth_json TEXT,
    verdict TEXT CHECK (verdict IS NULL OR verdict IN ('good', 'reject', 'lost', 'unknown')),
    defects_json TEXT,
    tooth_count INTEGER,
    pallet_id TEXT,
    slot_row INTEGER,
    slot_col INTEGER,
    reject_bin TEXT,
    status TEXT NOT NULL DEFAULT 'new',
    t_created REAL NOT NULL,
    t_updated REAL NOT NULL,
    t_done REAL,
    UNIQUE (lot_id, n)
);
CREATE TABLE part_steps (
    id INTEGER PRIMARY KEY,
    part_id TEXT NOT NULL REFERENCES parts(part_id),
    step TEXT NOT NULL,
    t_start REAL NOT NULL,
    t_end REAL NOT NULL,
    ok INTEGER NOT NULL,
    detail TEXT
);
CREATE TABLE alarms (
    id INTEGER PRIMARY KEY,
    lot_id TEXT REFERENCES lots(lot_id),
    part_id TEXT REFERENCES parts(part_id),
    code TEXT NOT NULL,
    category TEXT NOT NULL,
    message TEXT NOT NULL,
    t_raised REAL NOT NULL,
    t_cleared REAL
);
CREATE TABLE state_changes (
    id INTEGER PRIMARY KEY,
    lot_id TEXT REFERENCES lots(lot_id),
    state INTEGER NOT NULL,
    state_name TEXT NOT NULL,
    step TEXT,
    t_enter REAL NOT NULL,
    duration_s REAL NOT NULL
);
CREATE INDEX parts_lot ON parts(lot_id);
CREATE INDEX steps_part ON part_steps(part_id);
CREATE INDEX alarms_lot ON alarms(lot_id);
CREATE INDEX states_lot ON state_changes(lot_id);
"""

#: Schema 2 added the physical state: where the washers are, kept across lots and restarts.
SCHEMA_2_ADDED = """
CREATE TABLE pallets (
    pallet_id INTEGER PRIMARY KEY,
    rows INTEGER NOT NULL,
    cols INTEGER NOT NULL,
    t_loaded REAL NOT NULL,
    t_removed REAL
);
CREATE TABLE pallet_slots (
    pallet_id INTEGER NOT NULL REFERENCES pallets(pallet_id),
    slot_row INTEGER NOT NULL,
    slot_col INTEGER NOT NULL,
    part_id TEXT NOT NULL,
    state TEXT NOT NULL CHECK (state IN ('occupied', 'uncertain')),
    t REAL NOT NULL,
    PRIMARY KEY (pallet_id, slot_row, slot_col)
);
CREATE TABLE cell_state (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE intents (
    id INTEGER PRIMARY KEY,
    lot_id TEXT NOT NULL REFERENCES lots(lot_id),
    part_id TEXT NOT NULL,
    kind TEXT NOT NULL CHECK (kind IN ('pick', 'place', 'reject')),
    pallet_id INTEGER,
    slot_row INTEGER,
    slot_col INTEGER,
    detail TEXT,
    t_intent REAL NOT NULL,
    t_done REAL,
    outcome TEXT
);
CREATE TABLE operator_actions (
    id INTEGER PRIMARY KEY,
    action TEXT NOT NULL,
    detail TEXT,
    source TEXT NOT NULL,
    lot_id TEXT,
    t REAL NOT NULL
);
CREATE INDEX intents_open ON intents(t_done);
"""
