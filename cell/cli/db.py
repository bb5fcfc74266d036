"""`cell db`: the trace DB's schema: its version, and the in-place upgrade of a DB made by an older program."""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator

from cell.cli import GROUPS
from cell.errors import InputError


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("db", help=GROUPS["db"], description=__doc__)
    dsub = p.add_subparsers(dest="db_command", metavar="WHAT", required=True)
    u = dsub.add_parser(
        "upgrade",
        help="migrate a trace DB (SQLite or PostgreSQL) in place to this program's schema; creates an empty one",
    )
    u.add_argument("--db", required=True, metavar="PATH|URL", help="SQLite file or postgresql:// URL")
    u.add_argument(
        "--cell",
        default="cell",
        metavar="NAME",
        help="cell id given to the rows of a DB from before schema 3 (the cell config's name; default: cell)",
    )
    u.set_defaults(func=_upgrade)
    v = dsub.add_parser("version", help="print the schema version of a trace DB and this program's")
    v.add_argument("--db", required=True, metavar="PATH|URL", help="SQLite file or postgresql:// URL")
    v.add_argument("--json", action="store_true", help="print one JSON object")
    v.set_defaults(func=_version)


def _connect(db: str, *, must_exist: bool):
    from cell.trace.engine import make_engine, parse_target

    target = parse_target(db)
    if must_exist and target.path is not None and not target.path.is_file():
        raise InputError(db, "no such trace DB")
    return target, make_engine(target)


@contextlib.contextmanager
def _reachable(target, engine) -> Iterator[None]:
    """A server or file that refuses the connection (no such role, wrong password, no server) is one line."""
    import sqlalchemy as sa

    try:
        yield
    except sa.exc.OperationalError as exc:
        raise InputError(
            str(target), f"trace DB not reachable ({str(exc.orig).strip().splitlines()[0]})"
        ) from None
    finally:
        engine.dispose()


def _upgrade(args: argparse.Namespace) -> int:
    from cell.trace.engine import upgrade

    target, engine = _connect(args.db, must_exist=False)
    with _reachable(target, engine), engine.connect() as conn:
        conn.info["immediate"] = True
        with conn.begin():
            before, after = upgrade(conn, cell_id=args.cell)
    if before == after:
        print(f"{target}: schema {after}, already current")
    else:
        print(f"{target}: schema {'(new)' if before is None else before} -> {after}")
    return 0


def _version(args: argparse.Namespace) -> int:
    from cell.trace.engine import db_version, schema_state
    from cell.trace.schema import SCHEMA_VERSION

    target, engine = _connect(args.db, must_exist=True)
    with _reachable(target, engine), engine.connect() as conn, conn.begin():
        state, version = schema_state(conn)
        _, revision, _ = db_version(conn)
    out = {
        "db": str(target),
        "schema": version,
        "revision": revision,
        "program": SCHEMA_VERSION,
        "state": state,
    }
    print(json.dumps(out) if args.json else " ".join(f"{k} {v}" for k, v in out.items()))
    return 0
