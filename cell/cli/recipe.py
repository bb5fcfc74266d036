"""`cell recipe` commands: validate, show, list, author, qualify and release washer recipes."""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from cell.cli import GROUPS
from cell.cli import argtypes as num
from cell.core.strategy import FeederStrategy
from cell.errors import InputError, RecipeError
from cell.recipe import RECIPES_DIR, derive_recipe, list_recipes, load_recipe


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("recipe", help=GROUPS["recipe"], description=__doc__)
    p.add_argument(
        "--recipes-dir",
        type=Path,
        default=None,
        help=f"where recipe names are looked up (default {RECIPES_DIR})",
    )
    rsub = p.add_subparsers(dest="recipe_cmd", metavar="SUBCOMMAND")
    rsub.required = True

    v = rsub.add_parser("validate", help="check recipe files; exit 0 if all are valid, 2 otherwise")
    v.add_argument("files", nargs="+", metavar="FILE", help="recipe YAML files (or shipped recipe names)")
    v.add_argument("--json", action="store_true", help="print one JSON object with a result per file")
    v.set_defaults(func=_validate)

    s = rsub.add_parser("show", help="print a validated recipe (YAML, or JSON with --json)")
    s.add_argument("name", metavar="NAME", help="shipped recipe name or a YAML file")
    s.add_argument("--json", action="store_true", help="print one JSON object: name, digest, source, recipe")
    s.add_argument("--strategy", action="store_true", help="print the feeder decision table instead")
    s.add_argument(
        "--plan",
        action="store_true",
        help="print the compiled plan instead: every parameter vision, feeder strategy, inspection and runner read",
    )
    s.add_argument(
        "--config",
        default="sim",
        metavar="CELL",
        help="with --plan: the cell config (and its calibration) the plan is compiled for (default sim)",
    )
    s.set_defaults(func=_show)

    q = rsub.add_parser(
        "qualify",
        help="run a recipe over sample images and judge each against its labels; exit 1 if any image fails",
        description="The step before a new washer size goes to production: the recipe's vision on folders of "
        "sample feeder images and close-ups, a pass/fail table per image (washers found, pickable, orientation, "
        "tooth count, verdict, each measurement's margin to its tolerance) and an HTML page with the overlays.",
    )
    q.add_argument("recipe", metavar="RECIPE", help="shipped recipe name or a YAML file")
    q.add_argument("--feeder", required=True, type=Path, metavar="DIR", help="folder of feeder images")
    q.add_argument(
        "--labels",
        type=Path,
        metavar="CSV",
        help="feeder labels: image,washers[,pickable,correct,incorrect,px_per_mm]",
    )
    q.add_argument("--closeup", type=Path, metavar="DIR", help="folder of close-up images")
    q.add_argument(
        "--closeup-labels",
        type=Path,
        metavar="CSV",
        help="close-up labels: image,teeth[,notches,verdict,px_per_mm]",
    )
    q.add_argument(
        "--model", type=Path, metavar="M", help="orientation model (cell vision train) for the counts"
    )
    q.add_argument(
        "--px-per-mm",
        type=num.number(float, min=0.0, min_exclusive=True),
        metavar="S",
        help="feeder camera scale where the labels give none",
    )
    q.add_argument(
        "--inspection-px-per-mm",
        type=num.number(float, min=0.0, min_exclusive=True),
        metavar="S",
        help="close-up scale where the labels give none",
    )
    q.add_argument(
        "--html", type=Path, metavar="OUT.html", help="write the table and the overlays as one HTML page"
    )
    q.add_argument("--json", action="store_true", help="print one JSON object")
    q.add_argument(
        "--db",
        default=None,
        metavar="PATH|URL",
        help="record the result for the recipe's version in this trace DB",
    )
    q.add_argument(
        "--cell", default=None, metavar="NAME", help="with --db: cell id (default: the DB's one cell)"
    )
    q.add_argument(
        "--by", default=None, metavar="WHO", help="with --db: who ran it (default: your login name)"
    )
    q.set_defaults(func=_qualify)

    ls = rsub.add_parser("list", help="list the shipped recipes")
    ls.add_argument("--json", action="store_true", help="print one JSON object with the recipes")
    ls.set_defaults(func=_list)

    n = rsub.add_parser(
        "new", help="derive a recipe from another with --set changes, validated before writing"
    )
    n.add_argument(
        "--from", dest="base", required=True, metavar="NAME", help="recipe name or file to start from"
    )
    n.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="change one field (value parsed as YAML, e.g. geometry.od_mm=21.5); repeatable",
    )
    n.add_argument("-o", "--output", required=True, type=Path, metavar="OUT.yaml", help="file to write")
    n.add_argument("--force", action="store_true", help="overwrite OUT.yaml if it exists")
    n.add_argument("--json", action="store_true", help="print one JSON object: path, name, digest")
    n.set_defaults(func=_new)

    from cell.cli import recipe_release

    recipe_release.register(rsub)


def _validate(args: argparse.Namespace) -> int:
    results = []
    for f in args.files:
        try:
            r = load_recipe(f, recipes_dir=args.recipes_dir)
            results.append({"file": str(f), "ok": True, "name": r.name, "digest": r.digest, "error": None})
        except RecipeError as exc:
            results.append({"file": str(f), "ok": False, "name": None, "digest": None, "error": str(exc)})
    ok = all(r["ok"] for r in results)
    if args.json:
        print(json.dumps({"ok": ok, "results": results}))
    else:
        for r in results:
            if r["ok"]:
                print(f"ok    {r['file']}  {r['name']}  sha256:{r['digest'][:16]}")
            else:
                print(f"cell: error: {r['error']}", file=sys.stderr)
    return 0 if ok else 2


def _show(args: argparse.Namespace) -> int:
    r = load_recipe(args.name, recipes_dir=args.recipes_dir)
    if args.plan:
        return _show_plan(r, args)
    if args.json:
        out = {"name": r.name, "digest": r.digest, "source": str(r.source) if r.source else None}
        if args.strategy:
            out["strategy"] = [row.text() for row in r.feeder.strategy]
        else:
            out["recipe"] = r.canonical()
        print(json.dumps(out))
    elif args.strategy:
        print(FeederStrategy.from_recipe(r).format_table())
    else:
        print(f"# {r.name}  sha256:{r.digest}  (validated; source {r.source})")
        print(r.to_yaml(), end="")
    return 0


def _show_plan(r, args: argparse.Namespace) -> int:
    from cell.assemble import load_calibration
    from cell.config import load_config
    from cell.plan import plan_for_cell

    if args.strategy:
        raise InputError("--plan", "give --plan or --strategy, not both")
    cfg, cfg_path = load_config(args.config)
    plan = plan_for_cell(r, cfg, load_calibration(cfg, cfg_path))
    if args.json:
        print(json.dumps({"name": r.name, "config": str(cfg_path), "plan": plan.to_dict()}))
    else:
        print(f"# plan of {r.name} on cell {cfg.name} ({cfg_path})")
        print(plan.format())
    return 0


def _qualify(args: argparse.Namespace) -> int:
    from cell.qualify import qualify

    for opt, v in (("--px-per-mm", args.px_per_mm), ("--inspection-px-per-mm", args.inspection_px_per_mm)):
        if v is not None and not v > 0:
            raise InputError(opt, f"{v}: must be > 0")
    if args.html is not None and not (args.html.parent if str(args.html.parent) else Path(".")).is_dir():
        raise InputError("--html", f"{args.html}: directory {args.html.parent} does not exist")
    recipe = load_recipe(args.recipe, recipes_dir=args.recipes_dir)
    model = pin = None
    if args.model is not None:
        from cell.recipe_release import ModelPin
        from vision.orientation import OrientationModel

        pin = ModelPin.of(args.model)  # what an approval of this qualification pins: these bytes
        model = OrientationModel.load(
            pin.file, expect_recipe_digest=recipe.vision_digest, expect_sha256=pin.sha256
        )
    result = qualify(
        recipe,
        feeder_dir=args.feeder,
        feeder_labels=args.labels,
        closeup_dir=args.closeup,
        closeup_labels=args.closeup_labels,
        model=model,
        model_name=str(args.model) if args.model else None,
        px_per_mm=args.px_per_mm,
        inspection_px_per_mm=args.inspection_px_per_mm,
    )
    if args.html is not None:
        from cell.report.qualify_page import render_html

        write_atomic(args.html, render_html(result))
    recorded = None
    if args.db is not None:
        from cell.cli.recipe_release import open_db, who
        from cell.recipe_release import record_qualification

        with open_db(args) as db:
            recorded = record_qualification(db, recipe, result, by=who(args), model_pin=pin)
    if args.json:
        out = {**result.to_dict(), "html": str(args.html) if args.html else None}
        print(
            json.dumps(
                out | ({"version": recorded.version, "stage": recorded.stage.value} if recorded else {})
            )
        )
    else:
        print(result.format_table())
        if args.html is not None:
            print(f"wrote {args.html}")
        if recorded is not None:
            print(f"recorded in {args.db}: {recorded.label} {recorded.stage.value}")
    for r in result.failed:
        print(f"cell: error: {r.kind} image {r.image} fails: {'; '.join(r.failures)}", file=sys.stderr)
    return 0 if result.passed else 1


def _list(args: argparse.Namespace) -> int:
    base = args.recipes_dir or RECIPES_DIR
    rows = []
    for name in list_recipes(base):
        try:
            r = load_recipe(name, recipes_dir=base)
            g = r.geometry
            rows.append(
                {
                    "name": name,
                    "ok": True,
                    "od_mm": g.od_mm,
                    "tooth_count": g.tooth_count,
                    "notches": len(g.notch_positions_deg),
                    "digest": r.digest,
                    "description": r.description,
                    "error": None,
                }
            )
        except RecipeError as exc:
            rows.append({"name": name, "ok": False, "error": str(exc)})
    if args.json:
        print(json.dumps({"recipes_dir": str(base), "recipes": rows}))
        return 0
    if not rows:
        print(f"no recipes in {base}")
    for row in rows:
        if row["ok"]:
            print(
                f"{row['name']:<12} od {row['od_mm']:>5.1f} mm  {row['tooth_count']:>3} teeth  "
                f"{row['notches']} notches  sha256:{row['digest'][:12]}  {row['description']}"
            )
        else:
            print(f"{row['name']:<12} INVALID: {row['error']}")
    return 0


def write_atomic(path: Path, text: str) -> None:
    """Write ``text`` to a temporary file next to ``path`` and rename it over ``path``."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    if not directory.is_dir():
        raise InputError(str(path), f"directory {directory} does not exist")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _new(args: argparse.Namespace) -> int:
    out: Path = args.output
    if out.suffix not in (".yaml", ".yml"):
        raise InputError(str(out), "output must be a .yaml or .yml file")
    if out.exists() and not args.force:
        raise InputError(str(out), "exists; pass --force to overwrite")
    base = load_recipe(args.base, recipes_dir=args.recipes_dir)
    recipe = derive_recipe(base, args.sets)
    header = f"# Derived from {base.name} (sha256:{base.digest[:16]})"
    if args.sets:
        header += " with: " + " ".join(args.sets)
    write_atomic(out, header + "\n" + recipe.to_yaml())
    # what was written must load back to the same recipe
    written = load_recipe(out)
    if written.digest != recipe.digest:  # pragma: no cover - would be a serialisation bug
        raise RecipeError(str(out), "written recipe does not read back identically")
    if args.json:
        print(json.dumps({"path": str(out), "name": recipe.name, "digest": recipe.digest}))
    else:
        print(f"wrote {out}  {recipe.name}  sha256:{recipe.digest[:16]}")
    return 0
