"""`cell recipe status` and `cell recipe approve`: the release states of recipe versions in a trace DB (the same
rules as the HMI's Recipes area, :mod:`cell.recipe_release`)."""

from __future__ import annotations

import argparse
import getpass
import json
import sys
import time

from cell.errors import InputError


def register(rsub: argparse._SubParsersAction) -> None:
    s = rsub.add_parser(
        "status",
        help="the versions of a recipe (or of all) in a trace DB: digest, stage, who approved, lots that ran it",
        description="Stages, first matching rule wins: an engineer approved it -> approved; its last "
        "qualification passed -> qualified; its last qualification failed -> failed qualification; else draft.",
    )
    s.add_argument("name", nargs="?", metavar="NAME", help="recipe name (default: every recipe in the DB)")
    _db_args(s, acts=False)
    s.add_argument("--json", action="store_true", help="print one JSON object")
    s.add_argument("--rules", action="store_true", help="print the stage rules instead")
    s.set_defaults(func=_status)

    a = rsub.add_parser(
        "approve",
        help="approve a qualified recipe version for production; exit 1 (nothing written) if it may not be",
        description="Approves the version of the recipe file NAME (its digest) or --version N. Only a version "
        "whose last qualification (cell recipe qualify --db) passed can be approved; who and when is traced.",
    )
    a.add_argument("name", metavar="NAME", help="shipped recipe name or a YAML file")
    a.add_argument(
        "--version", type=int, default=None, metavar="N", help="a stored version instead of the file's"
    )
    _db_args(a)
    a.add_argument("--json", action="store_true", help="print one JSON object")
    a.set_defaults(func=_approve)


def _db_args(p: argparse.ArgumentParser, *, acts: bool = True) -> None:
    p.add_argument("--db", required=True, metavar="PATH|URL", help="the cell's trace DB")
    p.add_argument(
        "--cell", default=None, metavar="NAME", help="cell id (default: the one cell the DB holds)"
    )
    if acts:
        p.add_argument("--by", default=None, metavar="WHO", help="who acts (default: your login name)")


def who(args: argparse.Namespace) -> str:
    return args.by or f"cli:{getpass.getuser()}"


def open_db(args: argparse.Namespace, *, readonly: bool = False):
    from cell.trace import TraceDB

    return TraceDB(args.db, cell_id=args.cell, readonly=readonly)


def version_dict(v) -> dict:
    a, q = v.approval, v.last_qualification
    return {
        "name": v.name,
        "version": v.version,
        "digest": v.digest,
        "stage": v.stage.value,
        "created_by": v.created_by,
        "t_created": v.t_created,
        "approved_by": a.by if a else None,
        "t_approved": a.t if a else None,
        "model_pin": v.model_pin.to_dict() if v.model_pin else None,
        "qualification": None if q is None else {"passed": q.passed, "by": q.by, "t": q.t, **q.detail},
        "lots": list(v.lots),
    }


def _clock(t: float) -> str:
    return time.strftime("%Y-%m-%d %H:%M", time.localtime(t))


def _status(args: argparse.Namespace) -> int:
    from cell.recipe_release import format_rules, versions

    if args.rules:
        print(format_rules())
        return 0
    with open_db(args, readonly=True) as db:
        found = versions(db, args.name)
    if args.json:
        print(json.dumps({"db": str(args.db), "versions": [version_dict(v) for v in found]}))
        return 0
    if not found:
        print(f"no versions of {args.name or 'any recipe'} in {args.db}")
    for v in found:
        a = v.approval
        who_when = f" by {a.by} {_clock(a.t)}" if a else ""
        lots = ", ".join(v.lots) or "-"
        print(f"{v.label:<16} sha256:{v.digest[:12]}  {v.stage.value}{who_when}  lots: {lots}")
    return 0


def _approve(args: argparse.Namespace) -> int:
    from cell.recipe import load_recipe
    from cell.recipe_release import ReleaseRefused, approve, version_of

    with open_db(args) as db:
        if args.version is not None:
            name, version = args.name, args.version
        else:
            recipe = load_recipe(args.name, recipes_dir=args.recipes_dir)
            found = version_of(db, recipe)
            if found is None:
                raise InputError(
                    args.name,
                    f"{recipe.name} sha256:{recipe.digest[:12]} is not in {args.db}: qualify it first "
                    "(cell recipe qualify ... --db)",
                )
            name, version = recipe.name, found.version
        try:
            v = approve(db, name, version, by=who(args))
        except ReleaseRefused as exc:
            print(f"cell: refused: {exc}", file=sys.stderr)
            return 1
    if args.json:
        print(json.dumps(version_dict(v)))
    else:
        print(f"approved {v.label}  sha256:{v.digest[:16]}  by {v.approval.by}")
    return 0
