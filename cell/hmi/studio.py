"""The HMI's Recipes area for the process engineer: the recipe list with versions, digests, stages and lots; a
recipe's form, checked as it is typed by the recipe's own rules (:mod:`cell.recipe_form`); saving as a new
version; qualification on the cell's sample images (:func:`cell.qualify.qualify`, as ``cell recipe qualify``)
and approval (:mod:`cell.recipe_release`, as ``cell recipe approve``); the recipe's sample images (uploaded,
rendered, labelled by clicks) are :mod:`cell.hmi.studio_images`, the live preview of the identification as the
form is typed :mod:`cell.hmi.studio_preview`.

Only a user whose role may author recipes (``cell.auth.RIGHTS``: the engineer) sees or changes anything here;
every change is a POST with the session's CSRF token from the same origin, traced as ``hmi:USER``. Every file
and DB access runs in a worker thread, never on the runner's loop.
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import structlog
from starlette.requests import Request
from starlette.responses import JSONResponse, RedirectResponse, Response
from starlette.routing import Route

from cell import recipe_release as release
from cell.errors import InputError, RecipeError
from cell.qualify import IMAGE_SUFFIXES
from cell.recipe import RECIPES_DIR, list_recipes, load_recipe, validate_recipe
from cell.recipe_form import as_text, check_form, form_of
from cell.trace import TraceDB
from cell.trace.db import open_reader
from vision.errors import VisionInputError

log = structlog.get_logger("cell.hmi")
MAX_TRAIN_IMAGES = 64  # rendered scenes per training from the HMI (each costs about a second of CPU)
TRAIN_SEED = 1
NAME = re.compile(r"^[a-z0-9][a-z0-9-]{0,63}$")  # a recipe name (the model's pattern): never a path
#: Plain-language advice per failed check of a qualification (the check names of :mod:`cell.qualify`).
ADVICE = {
    "washers": "The feeder images show another number of washers than labelled. Washers that touch form one "
    "blob and count as one: label them so, or take images where they lie apart; check the feeder size window.",
    "pickable": "Fewer washers are pickable than labelled: check vision.feeder.clearance_mm and the size window.",
    "correct": "The orientation model disagrees with the labels: add images of the side it gets wrong, retrain.",
    "incorrect": "The orientation model disagrees with the labels: add images of the side it gets wrong, retrain.",
    "teeth": "The close-up's tooth count differs from the label: check geometry.tooth_count, pitch_deg and the "
    "notches against the part.",
    "notches": "The notches found differ from the label: check geometry.notch_positions_deg and pitch_deg.",
    "verdict": "A good part was judged a defect (or a bad one good): compare the geometry and its tolerances "
    "with the part; measure the close-up again.",
}


@dataclass(frozen=True)
class StudioSettings:
    """Where the area reads and writes recipes, where the sample images of each recipe are, and the inspection
    rig's scale (the measure of a close-up)."""

    recipes_dir: Path = RECIPES_DIR
    samples_dir: Path | None = None
    inspection_px_per_mm: float | None = None
    cfg: Any = None  # the cell config (a recipe's plan on this cell, for training); None: no training here
    max_draft_images: int = 64  # images kept per recipe (hmi.max_draft_images)
    max_draft_bytes: int = 256 * 1024 * 1024  # bytes of images kept per recipe (hmi.max_draft_mib)

    @classmethod
    def of(cls, cfg) -> StudioSettings:
        """From a cell config (``hmi.recipes_dir``, ``hmi.samples_dir``, ``calibration.inspection_px_per_mm``,
        ``hmi.max_draft_images``, ``hmi.max_draft_mib``)."""
        return cls(
            Path(cfg.hmi.recipes_dir) if cfg.hmi.recipes_dir else RECIPES_DIR,
            Path(cfg.hmi.samples_dir) if cfg.hmi.samples_dir else None,
            cfg.calibration.inspection_px_per_mm,
            cfg,
            cfg.hmi.max_draft_images,
            cfg.hmi.max_draft_mib * 1024 * 1024,
        )


@dataclass(frozen=True)
class Row:
    """One recipe of the list: its file (if any) and its stored versions."""

    name: str
    file_digest: str | None
    file_error: str | None
    file_version: release.RecipeVersion | None
    versions: tuple[release.RecipeVersion, ...]
    other_lots: tuple[str, ...]  # lots of this name that ran a digest no stored version has


def advice(failures: list[str]) -> list[str]:
    """What to do about a failed qualification, one line per kind of failure, in the order met."""
    out = []
    for failure in failures:
        for check, text in ADVICE.items():
            if (f": {check} " in failure or f"; {check} " in failure) and text not in out:
                out.append(text)
    return out or ["An image could not be measured: look at its overlay with `cell recipe qualify --html`."]


class Studio:
    """The Recipes area of ``app`` (a :class:`cell.hmi.app.HmiApp`): ``routes`` go before the app's catch-all."""

    #: The close-up named so is the inspection camera's last (the Measure form's and the inspection's choice).
    CAMERA = "camera"

    def __init__(self, app, settings: StudioSettings) -> None:
        self.app = app
        self.recipes_dir = Path(settings.recipes_dir)
        self.samples_dir = Path(settings.samples_dir) if settings.samples_dir is not None else None
        if self.samples_dir is None and self.recipes_dir.resolve() != RECIPES_DIR.resolve():
            self.samples_dir = self.recipes_dir / "samples"  # with the drafts; never in the shipped recipes/
        self.px_per_mm = settings.inspection_px_per_mm
        self.cfg = settings.cfg
        self.routes = [
            Route("/recipes", self.list_page, methods=["GET"]),
            Route("/recipes/new", self.new, methods=["POST"]),
            Route("/recipes/{name:str}", self.recipe_page, methods=["GET"]),
            Route("/recipes/{name:str}/v/{version:int}", self.version_page, methods=["GET"]),
            Route("/recipes/{name:str}/check", self.check, methods=["POST"]),
            Route("/recipes/{name:str}/save", self.save, methods=["POST"]),
            Route("/recipes/{name:str}/qualify", self.qualify, methods=["POST"]),
            Route("/recipes/{name:str}/approve", self.approve, methods=["POST"]),
            Route("/recipes/{name:str}/measure", self.measure, methods=["POST"]),
            Route("/recipes/{name:str}/train", self.train, methods=["POST"]),
        ]
        from cell.hmi.studio_images import DraftCap, SampleImages

        # uploads, rendered feeder images, labels by clicks; at most so many images and bytes per recipe
        self.images = SampleImages(self, DraftCap(settings.max_draft_images, settings.max_draft_bytes))
        self.routes += self.images.routes
        from cell.hmi.studio_preview import Preview

        self.routes += Preview(self).routes  # the feeder image identified with the recipe as typed

    # ------------------------------------------------------------------ helpers
    def _engineer(self, request: Request):
        """(session, refusal) of a page of the area: only an author sees it."""
        sess = self.app._session(request)
        if sess is None:
            return None, RedirectResponse("/login", 303)
        if not sess.user.may_author:
            msg = f"the Recipes area is for engineers; {sess.user.name} is {sess.user.role}"
            return None, self.app._html("error.html", 403, msg=msg)
        return sess, None

    def _page(self, name: str, sess, request: Request, status: int = 200, **ctx) -> Response:
        base = self.app._live_context("recipes", sess) | {"msg": request.query_params.get("msg")}
        return self.app._html(name, status, **(base | ctx))

    def _back(self, name: str | None, message: str) -> Response:
        where = f"/recipes/{name}" if name else "/recipes"
        return RedirectResponse(f"{where}?msg={quote(message)}", 303)

    def _db(self, *, write: bool = False) -> TraceDB | None:
        path = self.app.db_path
        if write:  # the cell's own file (the runner writes it too): short transactions, off the runner's loop
            return TraceDB(path, cell_id=self.app.cell_id)
        return open_reader(path, self.app.cell_id) if path.is_file() else None

    def _versions(self, name: str | None = None) -> list[release.RecipeVersion]:
        db = self._db()
        if db is None:
            return []
        with db:
            return release.versions(db, name)

    def _load(self, name: str):
        return load_recipe(name, recipes_dir=self.recipes_dir)

    def recipe_file(self, name: str) -> Path:
        return self.recipes_dir / f"{name}.yaml"

    def exists(self, name: str) -> bool:
        return bool(NAME.match(name)) and self.recipe_file(name).is_file()

    def _samples(self, name: str) -> Path | None:
        return self.samples_dir / name if self.samples_dir is not None else None

    # ------------------------------------------------------------------ pages
    def _rows(self) -> list[Row]:
        stored: dict[str, list[release.RecipeVersion]] = {}
        for v in self._versions():
            stored.setdefault(v.name, []).append(v)
        other: dict[str, list[str]] = {}
        db = self._db()
        if db is not None:
            with db:
                known = {(v.name, v.digest) for vs in stored.values() for v in vs}
                for lot in db.lots():
                    if (lot.recipe_name, lot.recipe_digest) not in known:
                        other.setdefault(lot.recipe_name, []).append(lot.lot_id)
        rows = []
        for name in sorted(set(list_recipes(self.recipes_dir)) | set(stored)):
            digest = error = None
            try:
                digest = self._load(name).digest
            except RecipeError as exc:
                error = exc.message if self.recipe_file(name).is_file() else "no file (versions only)"
            mine = tuple(stored.get(name, ()))
            current = next((v for v in mine if v.digest == digest), None)
            rows.append(Row(name, digest, error, current, mine, tuple(other.get(name, ()))))
        return rows

    async def list_page(self, request: Request) -> Response:
        sess, refusal = self._engineer(request)
        if refusal is not None:
            return refusal
        rows = await asyncio.to_thread(self._rows)
        return self._page(
            "recipes.html", sess, request, rows=rows, names=[r.name for r in rows if r.file_digest]
        )

    def _recipe_context(self, name: str) -> dict:
        recipe = self._load(name)
        mine = self._versions(name)
        current = next((v for v in mine if v.digest == recipe.digest), None)
        samples = self._samples(name)
        return {
            "recipe": recipe,
            "form": form_of(recipe.canonical()),
            "versions": mine[::-1],
            "current": current,
            "refusal": release.approval_refusal(current)
            if current
            else "save it first: it is not a version yet",
            "advice": advice(current.last_qualification.detail.get("failures", []))
            if current and current.last_qualification and not current.last_qualification.passed
            else [],
            "samples": samples if samples is not None and samples.is_dir() else None,
            "samples_wanted": samples,
            "closeups": self.closeups(name),
            "camera": self.CAMERA,
            "feeder_images": self.images.feeder_images(name),
            "max_upload_bytes": self.app.asgi.bounds.max_upload_bytes,  # the page refuses a larger file itself
            "draft_images": self.images.images(name),
            "draft_usage": self.images.usage_text(name),
            "px_per_mm": self.px_per_mm,
            "measured": None,
            "errors": {},
        }

    def closeups(self, name: str) -> list[str]:
        """What the Measure form offers: the inspection camera's last close-up, the recipe's sample close-ups."""
        out = [self.CAMERA] if self.app.hub.controller.last_inspection is not None else []
        samples = self._samples(name)
        if samples is not None and (samples / "closeup").is_dir():
            out += sorted(
                p.name for p in (samples / "closeup").iterdir() if p.suffix.lower() in IMAGE_SUFFIXES
            )
        return out

    async def recipe_page(self, request: Request) -> Response:
        sess, refusal = self._engineer(request)
        if refusal is not None:
            return refusal
        name = request.path_params["name"]
        if not NAME.match(name):
            return self.app._html("error.html", 404, msg=f"no recipe {name!r}")
        try:
            ctx = await asyncio.to_thread(self._recipe_context, name)
        except RecipeError as exc:
            return self.app._html("error.html", 404, msg=str(exc))
        return self._page("recipe.html", sess, request, **ctx)

    async def version_page(self, request: Request) -> Response:
        sess, refusal = self._engineer(request)
        if refusal is not None:
            return refusal
        name, n = request.path_params["name"], request.path_params["version"]
        found = next((v for v in await asyncio.to_thread(self._versions, name) if v.version == n), None)
        if found is None:
            return self.app._html("error.html", 404, msg=f"no version {n} of recipe {name!r} in the trace DB")
        return self._page("recipe_version.html", sess, request, v=found)

    # ------------------------------------------------------------------ changes
    async def _post(self, request: Request):
        sess, form, refusal = await self.app._authorised_post(request, right="author")
        name = request.path_params.get("name")
        if refusal is None and name is not None and not NAME.match(name):
            refusal = self.app._reply(request, 404, f"no recipe {name!r}")
        return sess, form, name, refusal

    async def check(self, request: Request) -> Response:
        """The form as typed, checked: ``{"ok": bool, "errors": {input path: the broken rule}}``; writes nothing."""
        _sess, form, name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        try:
            base = await asyncio.to_thread(self._load, name)
        except RecipeError as exc:
            return JSONResponse({"ok": False, "errors": {"": str(exc)}}, 404)
        checked = check_form(base, form)
        return JSONResponse({"ok": checked.recipe is not None, "errors": checked.errors})

    async def save(self, request: Request) -> Response:
        sess, form, name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        try:
            base = await asyncio.to_thread(self._load, name)
        except RecipeError as exc:
            return self._back(None, str(exc))
        checked = check_form(base, form)
        if checked.recipe is None:
            ctx = await asyncio.to_thread(self._recipe_context, name)
            ctx |= {"form": form_of(checked.data), "errors": checked.errors}
            msg = f"not saved: {len(checked.errors)} field(s) break a rule; nothing was written"
            return self._page("recipe.html", sess, request, 400, **(ctx | {"msg": msg}))
        if checked.recipe.digest == base.digest:
            return self._back(name, "no change: nothing was written")
        who = f"hmi:{sess.user.name}"
        v = await asyncio.to_thread(self._write, checked.recipe, who)
        return self._back(
            name, f"saved {v.label} (sha256:{v.digest[:12]}), {v.stage.value}: qualify it, then approve"
        )

    def _write(self, recipe, who: str) -> release.RecipeVersion:
        """The file and its version: the file is renamed into place only once the version is in the DB, so a
        failure leaves the old file (and at most an unused version, never a file the DB does not know)."""
        path = self.recipe_file(recipe.name)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=self.recipes_dir)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as fh:
                fh.write(f"# {recipe.name}, saved in the HMI's Recipes area by {who}\n" + recipe.to_yaml())
                fh.flush()
                os.fsync(fh.fileno())
            with self._db(write=True) as db:
                v = release.register(db, recipe, by=who)
            os.replace(tmp, path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise
        log.info("hmi.recipe_saved", recipe=recipe.name, version=v.version, by=who)
        return v

    async def new(self, request: Request) -> Response:
        sess, form, _name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        name, base_name = form.get("name", "").strip(), form.get("base", "")
        if not NAME.match(base_name):
            return self._back(None, f"refused: no recipe {base_name!r} to start from")
        try:
            base = await asyncio.to_thread(self._load, base_name)
            recipe = validate_recipe(base.canonical() | {"name": name}, f"new recipe from {base.name}")
        except RecipeError as exc:
            return self._back(None, f"refused: {exc.message}")
        if self.recipe_file(recipe.name).exists():
            return self._back(None, f"refused: recipe {recipe.name} exists already; open it to change it")
        v = await asyncio.to_thread(self._write, recipe, f"hmi:{sess.user.name}")
        return self._back(recipe.name, f"created {v.label} from {base.name}: measure, edit, qualify, approve")

    async def qualify(self, request: Request) -> Response:
        sess, _form, name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        samples = self._samples(name)
        if samples is None or not samples.is_dir():
            return self._back(
                name, f"refused: no sample images for {name} (put them in {samples or 'hmi.samples_dir'})"
            )
        try:
            v = await asyncio.to_thread(self._qualify, name, samples, f"hmi:{sess.user.name}")
        except InputError as exc:
            return self._back(name, f"refused: {exc}")
        q = v.last_qualification
        verdict = (
            "qualifies: an engineer may approve it" if q.passed else "does NOT qualify: see what to do below"
        )
        return self._back(name, f"{v.label} {verdict} ({q.detail['summary']})")

    def _qualify(self, name: str, samples: Path, who: str) -> release.RecipeVersion:
        """``cell recipe qualify`` on ``samples`` (``feeder/`` with ``feeder_labels.csv``, ``closeup/`` with
        ``closeup_labels.csv``), recorded for the recipe's version."""
        from cell.qualify import qualify

        recipe = self._load(name)
        self.images.recount_all(name)  # the counts as the recipe's identification finds the washers now
        labels = {n: samples / f"{n}_labels.csv" for n in ("feeder", "closeup")}
        model = pin = None
        if recipe.model_path() is not None:  # the orientation counts too (cell recipe qualify --model)
            from vision.orientation import OrientationModel

            pin = release.ModelPin.of(recipe.model_path())  # what an approval pins: these bytes
            model = OrientationModel.load(
                pin.file, expect_recipe_digest=recipe.vision_digest, expect_sha256=pin.sha256
            )
        result = qualify(
            recipe,
            model=model,
            model_name=recipe.vision.orientation.model,
            feeder_dir=samples / "feeder",
            feeder_labels=labels["feeder"] if labels["feeder"].is_file() else None,
            closeup_dir=samples / "closeup" if (samples / "closeup").is_dir() else None,
            closeup_labels=labels["closeup"] if labels["closeup"].is_file() else None,
        )
        with self._db(write=True) as db:
            return release.record_qualification(db, recipe, result, by=who, model_pin=pin)

    async def approve(self, request: Request) -> Response:
        sess, form, name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        try:
            version = int(form.get("version", ""))
        except ValueError:
            return self._back(name, "refused: save the recipe first: it is not a version yet")
        try:
            v = await asyncio.to_thread(self._approve, name, version, f"hmi:{sess.user.name}")
        except release.ReleaseRefused as exc:
            return self._back(name, f"refused: {exc}")
        return self._back(name, f"approved {v.label} for production")

    def _approve(self, name: str, version: int, who: str) -> release.RecipeVersion:
        with self._db(write=True) as db:
            return release.approve(db, name, version, by=who)

    async def measure(self, request: Request) -> Response:
        """Measure a close-up (the inspection camera's last, or a sample) and show the geometry it proposes in the
        form, checked by the recipe's rules; nothing is written until the engineer saves."""
        sess, form, name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        which = form.get("closeup", "")
        try:
            px_per_mm = float(form.get("px_per_mm", ""))
            if not (px_per_mm > 0 and math.isfinite(px_per_mm)):
                raise ValueError
        except ValueError:
            return self._back(name, f"refused: px_per_mm = {form.get('px_per_mm')!r}: must be a number > 0")
        if which not in self.closeups(name):
            return self._back(name, f"refused: no close-up {which!r} to measure")
        try:
            ctx = await asyncio.to_thread(self._measure, name, which, px_per_mm)
        except (VisionInputError, InputError) as exc:
            return self._back(name, f"refused: {which} could not be measured: {exc}")
        n = len(ctx["errors"])
        msg = f"geometry proposed from {which} at {px_per_mm} px/mm: " + (
            "review it, then save" if not n else f"{n} field(s) break a rule: edit them, then save"
        )
        return self._page("recipe.html", sess, request, **(ctx | {"msg": msg}))

    def _measure(self, name: str, which: str, px_per_mm: float) -> dict:
        from cell.geometry_proposal import propose_geometry
        from vision.imageio import read_gray
        from vision.teeth import InspectParams, inspect_closeup

        if which == self.CAMERA:
            image = self.app.hub.controller.last_inspection[0]
        else:
            image = read_gray(self._samples(name) / "closeup" / which)
        inspection = inspect_closeup(image, InspectParams(px_per_mm=px_per_mm))
        ctx = self._recipe_context(name)
        base = ctx["recipe"]
        proposal = propose_geometry(inspection, px_per_mm, base.canonical()["geometry"])
        checked = check_form(base, {f"geometry.{k}": as_text(v) for k, v in proposal.geometry.items()})
        return ctx | {
            "form": form_of(checked.data),
            "errors": checked.errors,
            "measured": proposal.measured,
            "measured_from": which,
            "px_per_mm": px_per_mm,
        }

    async def train(self, request: Request) -> Response:
        """Train the orientation model on feeder scenes rendered from the recipe's geometry with the simulator
        (the cell's own path, :func:`cell.model_store.train_synthetic`, as ``cell vision train --synthetic``),
        or (``source=labelled``) on the recipe's labelled feeder images (as ``cell vision train --labels``):
        the comparison table and, when a classifier qualifies, the model saved beside the recipes and
        proposed in the form (written into the recipe when the engineer saves)."""
        sess, form, name, refusal = await self._post(request)
        if refusal is not None:
            return refusal
        n = None  # the labelled images
        if form.get("source") != "labelled":
            try:
                n = int(form.get("images", ""))
                if not 2 <= n <= MAX_TRAIN_IMAGES:
                    raise ValueError
            except ValueError:
                return self._back(
                    name,
                    f"refused: images = {form.get('images')!r}: must be a whole number 2..{MAX_TRAIN_IMAGES}",
                )
        if self.cfg is None:
            return self._back(name, "refused: training needs the cell's config and feeder camera")
        try:
            ctx = await asyncio.to_thread(self._train, name, n)
        except (VisionInputError, InputError) as exc:
            return self._back(name, f"refused: training failed: {exc}")
        t, on = ctx["training"], "the labelled images" if n is None else f"{n} rendered scenes"
        if t["model"]:
            msg = f"trained on {on}: {t['classifier']} qualifies; saved {t['model']}: save the recipe to use it, then qualify"
        else:
            msg = f"no classifier qualifies on {on}: nothing saved; see what to do below"
        return self._page("recipe.html", sess, request, **(ctx | {"msg": msg}))

    def _train(self, name: str, n: int | None) -> dict:
        """``n`` rendered scenes (``cell vision train --synthetic``), or None: the labelled feeder images of
        the recipe's samples (``cell vision train --labels``), through the same training code."""
        from cell.model_store import train_synthetic
        from cell.plan import plan_for_cell
        from cell.training import next_steps, setup_for_plan, train, training_set
        from vision.orientation import training_warnings

        ctx = self._recipe_context(name)
        recipe = ctx["recipe"]
        calibration = self.app.hub.controller.vision.calibration
        plan = plan_for_cell(recipe, self.cfg, calibration)
        if n is None:
            setup = setup_for_plan(plan)
            images, labels, names = self.images.labelled_training(name)
            data = training_set(setup, images, labels, names)
            warned = training_warnings(data)
            if warned:
                raise InputError("train", "; ".join(warned) + ": label more images")
            model = train(setup, data, seed=TRAIN_SEED, description=f"{len(images)} labelled feeder images")
        else:
            model = train_synthetic(plan, calibration, n, TRAIN_SEED)
        table = model.comparison
        saved = None
        if table.qualified:
            saved = f"models/{recipe.name}-{recipe.vision_digest[:12]}.model"
            (self.recipes_dir / "models").mkdir(exist_ok=True)
            model.save(self.recipes_dir / saved)
            checked = check_form(recipe, {"vision.orientation.model": saved})
            ctx |= {"form": form_of(checked.data), "errors": checked.errors}
        advice_lines = (
            []
            if table.qualified
            else next_steps(table, data, setup)
            if n is None
            else [
                f"Render more scenes (now {n}; try {min(2 * n, MAX_TRAIN_IMAGES)}): each scene adds washers of both "
                "sides under another light.",
                *(f"The closest classifier misses a gate: {g}." for g in table.gate_failures()),
            ]
        )
        training = {
            "table": table.format_table(),
            "classifier": model.classifier,
            "model": saved,
            "advice": advice_lines,
        }
        return ctx | {"training": training}
