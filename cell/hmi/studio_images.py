"""The Recipes area's sample images of a recipe: close-ups and feeder images uploaded (a few MB, streamed to a
file with the limit enforced while reading, decoded and checked off the event loop), feeder images rendered
from the geometry with the simulator (labelled with its truth: :mod:`cell.sample_render`, as ``cell vision
render``), the labelling of feeder images by clicks on
the washers the cell's identification finds, and a training on the labelled images (the path of ``cell vision
train --labels``).

The images and labels are kept with the recipe's draft, in its sample folder (``hmi.samples_dir/NAME``, else
``recipes_dir/samples/NAME``; never the shipped recipes), as ``cell recipe qualify`` reads them: ``feeder/``,
``feeder_labels.csv`` (counts), ``feeder_washers.csv`` (points, as ``cell vision train --labels``), ``closeup/``,
``closeup_labels.csv``. A folder that is a link (shared sample images) is read, never written. A draft keeps at
most so many images and bytes (:class:`DraftCap`, ``hmi.max_draft_images`` and ``hmi.max_draft_mib``): an
upload or a rendering past it is refused, saying so; an image is deleted with its label rows.
"""

from __future__ import annotations

import asyncio
import math
import os
import re
import tempfile
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import quote

import structlog
from starlette.requests import ClientDisconnect, Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from cell import feeder_labels as fl
from cell.errors import InputError
from cell.hmi.limits import BodyTooLarge
from cell.hmi.security import csrf_ok, same_origin
from cell.qualify import CLOSEUP_COLUMNS, IMAGE_SUFFIXES, read_labels, write_labels
from cell.sample_render import CLOSEUP_LABELS
from vision.errors import VisionInputError
from vision.imageio import decode_gray, write_image_atomic
from vision.orientation import NOT_A_WASHER

log = structlog.get_logger("cell.hmi")

KINDS = ("feeder", "closeup")
#: An image file's name as uploaded (its stem is kept, as .png): never a path.
FILE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")
#: The sides an uploaded image may have, px: a washer needs some pixels; the cameras give 5 Mpx.
MIN_SIDE_PX, MAX_SIDE_PX = 64, 8192
MAX_RENDER_IMAGES = 8  # feeder scenes or close-ups rendered per click (about a second of CPU each at most)
#: The seed of the rendered close-ups: the K-th is the simulator's part (SEED, K), so each click renders new ones
CLOSEUP_SEED = 0
#: A label as the page names it -> its value in the labels file.
BRUSHES = {"correct": 1, "incorrect": 0, "not-a-washer": NOT_A_WASHER, "none": fl.UNLABELLED}
UPLOAD_PATHS = (r"/recipes/[a-z0-9][a-z0-9-]{0,63}/upload/(feeder|closeup)",)


@dataclass(frozen=True)
class DraftCap:
    """How many images, and how many bytes of them, one recipe's sample folder keeps."""

    images: int = 64
    bytes: int = 256 * 1024 * 1024

    def refusal(self, name: str, have: tuple[int, int], adding: tuple[int, int]) -> str | None:
        """Why adding ``adding`` (images, bytes) to the ``have`` (images, bytes) of recipe ``name`` is refused, or
        None when it fits."""
        (n, size), (more, more_bytes) = have, adding
        if n + more > self.images:
            room = max(0, self.images - n)
            return (
                f"{name} keeps {n} images and may keep {self.images} (hmi.max_draft_images)"
                + (f": {room} more fit" if room else "")
                + "; delete some first"
            )
        if size + more_bytes > self.bytes:
            return (
                f"{name}'s images take {_mib(size)} MiB; {_mib(more_bytes)} MiB more would pass the "
                f"{_mib(self.bytes)} MiB it may keep (hmi.max_draft_mib); delete some first"
            )
        return None


def _mib(n: int) -> str:
    return f"{n / (1024 * 1024):.1f}"


class SampleImages:
    """The image routes of ``studio`` (a :class:`cell.hmi.studio.Studio`)."""

    UPLOAD_PATHS = UPLOAD_PATHS  # the paths whose body may be an image (cell.hmi.limits.Bounded)

    def __init__(self, studio, cap: DraftCap | None = None) -> None:
        self.studio = studio
        self.app = studio.app
        self.cap = cap or DraftCap()
        self.routes = [
            Route("/recipes/{name:str}/images/delete", self.delete, methods=["POST"]),
            Route("/recipes/{name:str}/upload/{kind:str}", self.upload, methods=["POST"]),
            Route("/recipes/{name:str}/render", self.render, methods=["POST"]),
            Route("/recipes/{name:str}/render-closeups", self.render_closeups, methods=["POST"]),
            Route("/recipes/{name:str}/image/{kind:str}/{file:str}", self.image, methods=["GET"]),
            Route("/recipes/{name:str}/feeder/{file:str}", self.label_page, methods=["GET"]),
            Route("/recipes/{name:str}/feeder/{file:str}/label", self.label, methods=["POST"]),
        ]

    # ------------------------------------------------------------------ where
    def folder(self, name: str) -> Path | None:
        return self.studio._samples(name)

    def _writable(self, name: str, kind: str, action: str = "upload") -> Path:
        """The folder an image of ``kind`` is written to; InputError naming ``action`` if it may not be written."""
        base = self.folder(name)
        if base is None:
            raise InputError(
                action, "no sample folder: set hmi.samples_dir (images are not kept in recipes/)"
            )
        for p in (base, base / kind):
            if p.is_symlink():
                raise InputError(action, f"{p} is a link to shared images: read, never written")
        return base / kind

    def feeder_images(self, name: str) -> list[str]:
        return self._files(name, "feeder")

    def closeup_images(self, name: str) -> list[str]:
        return self._files(name, "closeup")

    def closeup_label(self, name: str, file: str) -> dict:
        """The label row of sample close-up ``file`` (teeth, notches, verdict, px_per_mm; {} without one)."""
        base = self.folder(name)
        path = base / CLOSEUP_LABELS if base is not None else None
        return (read_labels(path, CLOSEUP_COLUMNS, "teeth") if path and path.is_file() else {}).get(file, {})

    def _files(self, name: str, kind: str) -> list[str]:
        base = self.folder(name)
        if base is None or not (base / kind).is_dir():
            return []
        return sorted(p.name for p in (base / kind).iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)

    def images(self, name: str) -> list[str]:
        """Every image of the draft as ``KIND/FILE`` (what the Delete form offers)."""
        return [f"{kind}/{f}" for kind in KINDS for f in self._files(name, kind)]

    def usage(self, name: str) -> tuple[int, int]:
        """(images, bytes) the draft's sample folder keeps."""
        base = self.folder(name)
        files = [base / i for i in self.images(name)] if base is not None else []
        return len(files), sum(p.stat().st_size for p in files)

    def usage_text(self, name: str) -> str:
        n, size = self.usage(name)
        return f"{n} of {self.cap.images} images, {_mib(size)} of {_mib(self.cap.bytes)} MiB"

    def _room(self, name: str, images: int, size: int = 0) -> None:
        """InputError when ``images`` more images of ``size`` bytes would pass the draft's cap."""
        why = self.cap.refusal(name, self.usage(name), (images, size))
        if why is not None:
            raise InputError("cap", why)

    # ------------------------------------------------------------------ upload
    def _refuse(self, status: int, message: str) -> Response:
        return JSONResponse({"ok": False, "message": message}, status)

    async def upload(self, request: Request) -> Response:
        """The raw image as the body (``fetch`` of the page's file input), the form token in ``X-CSRF-Token``,
        the file's name and its labels in the query: checked before a byte of the body is read."""
        name, kind = request.path_params["name"], request.path_params["kind"]
        q = request.query_params
        sess = self.app._session(request)
        if not same_origin(request.headers, request.headers.get("host")):
            return self._refuse(403, "refused: cross-site request")
        if sess is None:
            return self._refuse(401, "refused: log in first")
        if not csrf_ok(sess, request.headers.get("x-csrf-token")):
            return self._refuse(403, "refused: stale or missing form token; reload the page")
        if not sess.user.may_author:
            return self._refuse(
                403, f"refused: {sess.user.name} is {sess.user.role}: recipes are changed by an engineer"
            )
        file = q.get("file", "")
        stem = Path(file).stem
        if kind not in KINDS or not await asyncio.to_thread(self.studio.exists, name):
            return self._refuse(404, f"no recipe {name!r} with {kind!r} images")
        if not FILE_NAME.match(file) or not FILE_NAME.match(stem):
            return self._refuse(400, f"refused: file name {file!r}: letters, digits, '.', '_', '-' only")
        scale, verdict = None, q.get("verdict", "ok")
        if kind == "closeup":
            try:
                scale = float(q.get("px_per_mm", ""))
                if not (scale > 0 and math.isfinite(scale)):
                    raise ValueError
            except ValueError:
                return self._refuse(400, f"refused: px_per_mm = {q.get('px_per_mm')!r}: must be a number > 0")
            if verdict not in ("ok", "defect"):
                return self._refuse(400, f"refused: verdict = {verdict!r}: must be ok or defect")
        try:
            folder = await asyncio.to_thread(self._writable, name, kind)
            await asyncio.to_thread(self._room, name, 1)
            target = folder / f"{stem}.png"
            if await asyncio.to_thread(target.exists):
                raise InputError("upload", f"{target.name} exists already in {kind}/: give another name")
            tmp = await asyncio.to_thread(self._spool_file, folder)
        except InputError as exc:
            return self._refuse(409, f"refused: {exc.message}")
        limit = self.app.asgi.bounds.max_upload_bytes
        try:
            try:
                with open(tmp, "wb") as fh:  # chunks written in a worker: a slow disk never holds the loop
                    async for chunk in request.stream():
                        if chunk:
                            await asyncio.to_thread(fh.write, chunk)
            except BodyTooLarge:
                return self._refuse(
                    413, f"refused: {file} is over {limit // (1024 * 1024)} MiB; nothing kept"
                )
            except ClientDisconnect:  # the client went before its body ended: nothing kept
                log.info("hmi.upload_abandoned", recipe=name, image=file)
                return self._refuse(400, f"refused: {file} ended before its body; nothing kept")
            who = f"hmi:{sess.user.name}"
            msg = await asyncio.to_thread(self._accept, name, kind, tmp, file, target, scale, verdict, who)
        except (InputError, VisionInputError) as exc:
            return self._refuse(400, f"refused: {exc}; nothing kept")
        finally:
            tmp.unlink(missing_ok=True)
        where = f"/recipes/{name}/feeder/{target.name}" if kind == "feeder" else f"/recipes/{name}"
        return JSONResponse({"ok": True, "message": msg, "next": f"{where}?msg={quote(msg)}"})

    @staticmethod
    def _spool_file(folder: Path) -> Path:
        folder.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=".upload-", suffix=".tmp", dir=folder)
        os.close(fd)
        return Path(tmp)

    def _accept(self, name, kind, tmp: Path, file: str, target: Path, scale, verdict, who) -> str:
        """The spooled upload decoded and checked (format, size, dimensions), kept as a grey PNG with its
        label row; the message for the page. Runs in a worker thread."""
        raw = tmp.read_bytes()
        if not raw:
            raise InputError(file, "empty file")
        self._room(name, 1, len(raw))
        image = decode_gray(raw, file)
        h, w = image.shape
        if min(w, h) < MIN_SIDE_PX or max(w, h) > MAX_SIDE_PX:
            raise InputError(file, f"{w} x {h} px: each side must be {MIN_SIDE_PX}..{MAX_SIDE_PX} px")
        write_image_atomic(target, image)
        base = target.parent.parent
        if kind == "closeup":
            path = base / CLOSEUP_LABELS
            rows = read_labels(path, CLOSEUP_COLUMNS, "teeth") if path.is_file() else {}
            rows[target.name] = {"verdict": verdict, "px_per_mm": scale}
            write_labels(path, rows, (*CLOSEUP_COLUMNS, "px_per_mm"))
            msg = f"uploaded {target.name} ({w} x {h} px, a {'good' if verdict == 'ok' else 'defective'} part at {scale} px/mm): measure it"
        else:
            self._recount(name, target.name)
            msg = f"uploaded {target.name} ({w} x {h} px): click each washer to label it"
        log.info("hmi.image_uploaded", recipe=name, kind=kind, image=target.name, by=who, bytes=len(raw))
        return msg

    # ------------------------------------------------------------------ labels
    def _points_path(self, name: str) -> Path:
        return self.folder(name) / fl.POINTS_CSV

    def _points(self, name: str) -> dict[Path, list[fl.Point]]:
        p = self._points_path(name)
        return fl.read_points(p) if p.is_file() else {}

    def _identified(self, name: str, file: str):
        """(labelled washers, the points of the image, px/mm) of feeder image ``file``: the identification the
        cell uses for the recipe (its plan on this cell)."""
        from cell.plan import plan_for_cell
        from cell.sample_render import identified

        if self.studio.cfg is None:
            raise InputError("label", "labelling needs the cell's config and feeder camera")
        calibration = self.app.hub.controller.vision.calibration
        plan = plan_for_cell(self.studio._load(name), self.studio.cfg, calibration)
        path = self.folder(name) / "feeder" / file
        points = self._points(name).get(path, [])
        return identified(plan, path, points), points, calibration.px_per_mm

    def _recount(self, name: str, file: str) -> list[fl.Labelled]:
        washers, _points, px_per_mm = self._identified(name, file)
        fl.update_counts(self.folder(name) / fl.COUNTS_CSV, {file: fl.counts(washers, px_per_mm)})
        return washers

    def recount_all(self, name: str) -> None:
        """The counts of every feeder image labelled here again (the identification follows the recipe: a new
        geometry or size window finds other washers), before a qualification. Counts typed by hand for an
        image without points are the engineer's, never replaced; a linked folder is never written."""
        if self.studio.cfg is None:
            return
        try:
            self._writable(name, "feeder")
        except InputError:
            return
        labelled = {p.name for p in self._points(name)}
        rows = {}
        for file in self.feeder_images(name):
            if file in labelled:
                washers, _points, px_per_mm = self._identified(name, file)
                rows[file] = fl.counts(washers, px_per_mm)
        if rows:
            fl.update_counts(self.folder(name) / fl.COUNTS_CSV, rows)

    async def label_page(self, request: Request) -> Response:
        sess, refusal = self.studio._engineer(request)
        if refusal is not None:
            return refusal
        name, file = request.path_params["name"], request.path_params["file"]
        if file not in await asyncio.to_thread(self.feeder_images, name):
            return self.app._html("error.html", 404, msg=f"no feeder image {file!r} of recipe {name!r}")
        try:
            washers, _points, _ppm = await asyncio.to_thread(self._identified, name, file)
        except (InputError, VisionInputError) as exc:
            return self.app._html("error.html", 400, msg=str(exc))
        images = await asyncio.to_thread(self.feeder_images, name)
        i = images.index(file)
        size = await asyncio.to_thread(self._size, name, file)
        return self.studio._page(
            "recipe_label.html",
            sess,
            request,
            rname=name,
            file=file,
            washers=washers,
            size=size,
            prev=images[i - 1] if i > 0 else None,
            next_image=images[i + 1] if i + 1 < len(images) else None,
            summary=self._summary(washers),
        )

    def _size(self, name: str, file: str) -> tuple[int, int]:
        from vision.imageio import read_gray

        h, w = read_gray(self.folder(name) / "feeder" / file).shape
        return w, h

    @staticmethod
    def _summary(washers: list[fl.Labelled]) -> str:
        by = {word: sum(w.word == word for w in washers) for word in (*BRUSHES, "unlabelled")}
        pickable = sum(w.pickable for w in washers)
        return (
            f"{len(washers)} found ({pickable} pickable): {by['correct']} correct, {by['incorrect']} upside down, "
            f"{by['not-a-washer']} not a washer, {by['unlabelled']} unlabelled"
        )

    async def label(self, request: Request) -> Response:
        """Label the washer at (x, y) px: JSON with the image's washers and their labels."""
        _sess, form, name, refusal = await self.studio._post(request)
        if refusal is not None:
            return refusal
        file = request.path_params["file"]
        if file not in await asyncio.to_thread(self.feeder_images, name):
            return self._refuse(404, f"no feeder image {file!r} of recipe {name!r}")
        if form.get("label") not in BRUSHES:
            return self._refuse(400, f"refused: label {form.get('label')!r}: one of {', '.join(BRUSHES)}")
        try:
            x, y = float(form.get("x", "")), float(form.get("y", ""))
            if not (math.isfinite(x) and math.isfinite(y)):
                raise ValueError
        except ValueError:
            return self._refuse(400, f"refused: x, y = {form.get('x')!r}, {form.get('y')!r}: numbers (px)")
        try:
            washers = await asyncio.to_thread(self._label, name, file, x, y, BRUSHES[form["label"]])
        except (InputError, VisionInputError) as exc:
            return self._refuse(400, f"refused: {exc}")
        return JSONResponse(
            {
                "ok": True,
                "message": f"{file}: {self._summary(washers)}",
                "washers": [w.word for w in washers],
            }
        )

    def _label(self, name: str, file: str, x: float, y: float, label: int) -> list[fl.Labelled]:
        self._writable(name, "feeder", "label")
        washers, points, _ppm = self._identified(name, file)
        table = self._points(name)
        table[self.folder(name) / "feeder" / file] = fl.relabel(washers, points, x, y, label)
        fl.write_points(self._points_path(name), table)
        return self._recount(name, file)

    async def image(self, request: Request) -> Response:
        sess, refusal = self.studio._engineer(request)
        if refusal is not None:
            return refusal
        name, kind, file = (request.path_params[k] for k in ("name", "kind", "file"))
        base = self.folder(name) if await asyncio.to_thread(self.studio.exists, name) else None
        path = base / kind / file if base is not None and kind in KINDS and FILE_NAME.match(file) else None
        if path is None or path.suffix.lower() != ".png" or not await asyncio.to_thread(path.is_file):
            return Response("no such image", 404)
        return Response(await asyncio.to_thread(path.read_bytes), media_type="image/png")

    # ------------------------------------------------------------------ delete
    async def delete(self, request: Request) -> Response:
        """Delete one image of the draft (``image`` = ``KIND/FILE``) and its rows in the label files."""
        sess, form, name, refusal = await self.studio._post(request)
        if refusal is not None:
            return refusal
        image = form.get("image", "")
        if image not in await asyncio.to_thread(self.images, name):
            return self.studio._back(name, f"refused: no image {image!r} of recipe {name} to delete")
        kind, _, file = image.partition("/")
        try:
            await asyncio.to_thread(self._delete, name, kind, file, f"hmi:{sess.user.name}")
        except InputError as exc:
            return self.studio._back(name, f"refused: {exc.message}")
        usage = await asyncio.to_thread(self.usage_text, name)
        return self.studio._back(name, f"deleted {image} and its labels; the draft keeps {usage}")

    def _delete(self, name: str, kind: str, file: str, who: str) -> None:
        """The label rows first, then the file: a failure in between leaves an image without labels (shown,
        labelled again), never labels the qualification reads for a missing image."""
        folder = self._writable(name, kind, "delete")
        base = folder.parent
        if kind == "closeup":
            path = base / CLOSEUP_LABELS
            if path.is_file():
                rows = read_labels(path, CLOSEUP_COLUMNS, "teeth")
                if rows.pop(file, None) is not None:
                    write_labels(path, rows, (*CLOSEUP_COLUMNS, "px_per_mm"))
        else:
            table = self._points(name)
            if table.pop(folder / file, None) is not None:
                fl.write_points(self._points_path(name), table)
            if (base / fl.COUNTS_CSV).is_file():
                fl.update_counts(base / fl.COUNTS_CSV, {file: None})
        (folder / file).unlink()
        log.info("hmi.image_deleted", recipe=name, kind=kind, image=file, by=who)

    # ------------------------------------------------------------------ render
    async def render(self, request: Request) -> Response:
        """Feeder scenes rendered from the recipe's geometry with the cell's camera, labelled with the truth."""
        return await self._render_request(request, "feeder", "feeder_images")

    async def render_closeups(self, request: Request) -> Response:
        """Close-ups of good and defective parts (in turn) rendered from the recipe's geometry at the inspection
        camera's scale, labelled with their truth (teeth, notches, verdict): what qualification reads."""
        return await self._render_request(request, "closeup", "closeups")

    async def _render_request(self, request: Request, kind: str, field: str) -> Response:
        sess, form, name, refusal = await self.studio._post(request)
        if refusal is not None:
            return refusal
        try:
            n = int(form.get(field, ""))
            if not 1 <= n <= MAX_RENDER_IMAGES:
                raise ValueError
        except ValueError:
            return self.studio._back(
                name, f"refused: {field} = {form.get(field)!r}: must be a whole number 1..{MAX_RENDER_IMAGES}"
            )
        if self.studio.cfg is None:
            return self.studio._back(name, "refused: rendering needs the cell's config and its cameras")
        try:
            made = await asyncio.to_thread(self._render, name, kind, n, f"hmi:{sess.user.name}")
        except (InputError, VisionInputError) as exc:
            return self.studio._back(name, f"refused: {exc}")
        return self.studio._back(
            name,
            f"rendered {', '.join(made)} from the geometry, labelled with the simulator's truth: check them",
        )

    def _render(self, name: str, kind: str, n: int, who: str) -> list[str]:
        from cell.plan import plan_for_cell
        from cell.sample_render import render_closeups, render_feeder

        self._writable(name, kind, "render")
        self._room(name, n)
        calibration = self.app.hub.controller.vision.calibration
        plan = plan_for_cell(self.studio._load(name), self.studio.cfg, calibration)
        if kind == "feeder":
            made = render_feeder(plan, calibration, self.folder(name), n)
        elif plan.inspection_px_per_mm is None:
            raise InputError(
                "render", "close-ups need the inspection camera's scale: calibration.inspection_px_per_mm"
            )
        else:
            made = render_closeups(plan, self.folder(name), n, CLOSEUP_SEED)
        log.info("hmi.images_rendered", recipe=name, kind=kind, images=made, by=who)
        return made

    # ------------------------------------------------------------------ training
    def labelled_training(self, name: str) -> tuple:
        """(images, point labels, names) of the labelled feeder images: ``cell vision train --labels``."""
        from vision.imageio import read_gray

        table = self._points(name)
        if not table:
            raise InputError(
                "train", f"no labelled feeder images of {name}: render or upload some, label them"
            )
        paths = sorted(table)
        return [read_gray(p) for p in paths], [table[p] for p in paths], [p.name for p in paths]
