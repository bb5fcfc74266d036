"""The Recipes area's live previews, with the recipe as the form holds it now (its geometry and vision fields,
checked by the recipe's rules):

* a feeder image of the draft identified, drawn with the washers found, why each is not pickable, and the size
  window to scale: a PNG made by the cell's own identification (the recipe's plan on this cell,
  :func:`vision.identify.identify`) and :func:`vision.overlay.draw_size_window`;
* a sample close-up of the draft inspected as qualification judges it (:func:`cell.qualify.qualify_closeup`: the
  recipe's plan at the close-up's own scale, its label row's checks), drawn by
  :func:`vision.overlay_inspection.draw_inspection` (``inspection.png``), and the verdict, teeth, notches,
  defects and whether they agree with the label (``inspection.json``): a tolerance typed is judged at once.

Reads: a GET with the fields in the query (nothing is written, so no form token), for an engineer's session.
"""

from __future__ import annotations

import asyncio
from pathlib import Path

from starlette.requests import Request
from starlette.responses import JSONResponse, PlainTextResponse, Response
from starlette.routing import Route

from cell.errors import InputError, RecipeError
from cell.recipe_form import check_form
from cell.sample_render import CLOSEUP_LABELS
from vision.errors import VisionInputError

#: The form fields a preview takes: those the identification reads.
PREVIEW_FIELDS = ("geometry.", "vision.")


class Preview:
    """The preview route of ``studio`` (a :class:`cell.hmi.studio.Studio`)."""

    def __init__(self, studio) -> None:
        self.studio = studio
        # the last inspection and what it was of: the page asks for its drawing and its verdict at once
        self._last_inspection: tuple = (None, None)
        self.routes = [
            Route("/recipes/{name:str}/preview.png", self.preview, methods=["GET"]),
            Route("/recipes/{name:str}/inspection.{fmt:str}", self.inspection, methods=["GET"]),
        ]

    async def preview(self, request: Request) -> Response:
        _sess, refusal = self.studio._engineer(request)
        if refusal is not None:
            return refusal
        name = request.path_params["name"]
        q = request.query_params
        image = q.get("image", "")
        if not await asyncio.to_thread(self.studio.exists, name) or image not in await asyncio.to_thread(
            self.studio.images.feeder_images, name
        ):
            return PlainTextResponse(f"no feeder image {image!r} of recipe {name!r}", 404)
        fields = {k: v for k, v in q.items() if k.startswith(PREVIEW_FIELDS)}
        try:
            png, found = await asyncio.to_thread(self._draw, name, image, fields)
        except (InputError, VisionInputError) as exc:
            return PlainTextResponse(f"no preview: {exc}", 400)
        found_n, pickable_n, window = found
        return Response(
            png,
            media_type="image/png",
            headers={
                "Cache-Control": "no-store",
                "X-Washers-Found": str(found_n),
                "X-Washers-Pickable": str(pickable_n),
                "X-Size-Window-Px": f"{window[0]:.1f}..{window[1]:.1f}",
            },
        )

    async def inspection(self, request: Request) -> Response:
        """A sample close-up inspected with the recipe as typed: ``inspection.png`` drawn, ``inspection.json``
        the verdict and its checks against the close-up's label row."""
        _sess, refusal = self.studio._engineer(request)
        if refusal is not None:
            return refusal
        name, fmt = request.path_params["name"], request.path_params["fmt"]
        q = request.query_params
        image = q.get("image", "")
        if fmt not in ("png", "json"):
            return PlainTextResponse(f"no inspection.{fmt}: png or json", 404)
        if not await asyncio.to_thread(self.studio.exists, name) or image not in await asyncio.to_thread(
            self.studio.closeups, name
        ):
            return _refused(fmt, 404, f"no close-up {image!r} for recipe {name!r}")
        fields = {k: v for k, v in q.items() if k.startswith(PREVIEW_FIELDS)}
        try:
            result = await asyncio.to_thread(self._inspect, name, image, fields)
        except (InputError, VisionInputError) as exc:
            return _refused(fmt, 400, f"no inspection: {exc}")
        if fmt == "png":
            png = await asyncio.to_thread(_inspection_png, result)
            return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})
        res = result.inspection
        return JSONResponse(
            {
                "ok": True,
                "verdict": res.verdict,
                "teeth": res.tooth_count,
                "notches": len(res.notches_deg),
                "defects": sorted({d.kind for d in res.defects}),
                "px_per_mm": result.px_per_mm,
                "label_agrees": result.passed,
                "message": _inspection_text(result),
            },
            headers={"Cache-Control": "no-store"},
        )

    def _inspect(self, name: str, image: str, fields: dict[str, str]):
        """The :class:`cell.qualify.ImageResult` of close-up ``image`` (a sample's file name, or ``camera``: the
        inspection camera's last) with the recipe as typed, at the scale its label row gives (else the cell's
        inspection camera's)."""
        from cell.qualify import qualify_closeup

        camera = self.studio.app.hub.controller.last_inspection if image == self.studio.CAMERA else None
        folder = self.studio.images.folder(name)  # None: no sample folder (only the camera's close-up)
        path = folder / "closeup" / image if folder is not None else Path(image)
        labels = folder / CLOSEUP_LABELS if folder is not None else None
        # of the same recipe file, image (the camera's: the same frame) and label rows as they are now
        changed = [
            p.stat().st_mtime_ns if p is not None and p.is_file() else None
            for p in (path, labels, self.studio.recipe_file(name))
        ]
        key = (
            name,
            image,
            tuple(sorted(fields.items())),
            *changed,
            (camera[2], id(camera[0])) if camera else None,
        )
        last_key, last = self._last_inspection
        if key == last_key:
            return last
        if image == self.studio.CAMERA and camera is None:
            raise InputError(image, "the inspection camera has taken no close-up yet")
        recipe = self._typed(name, fields)
        row = {} if camera else self.studio.images.closeup_label(name, image)
        cfg = self.studio.cfg
        scale = row.get("px_per_mm") or (cfg.calibration.inspection_px_per_mm if cfg is not None else None)
        if scale is None:
            raise InputError(
                image, "no px/mm: give it in its label row, or set calibration.inspection_px_per_mm"
            )
        result = qualify_closeup(path, row, recipe, scale, pixels=camera[0] if camera else None)
        if result.error is not None:
            raise InputError(image, result.error)
        self._last_inspection = (key, result)
        return result

    def _typed(self, name: str, fields: dict[str, str]):
        """The recipe ``name`` with the typed ``fields``, checked by its rules (InputError naming the broken ones)."""
        try:
            base = self.studio._load(name)
        except RecipeError as exc:
            raise InputError(name, exc.message) from None
        checked = check_form(base, fields)
        if checked.recipe is None:
            broken = "; ".join(checked.errors.values())
            raise InputError("form", f"{len(checked.errors)} field(s) break a rule: {broken}")
        return checked.recipe

    def _draw(self, name: str, image: str, fields: dict[str, str]):
        """(PNG, (washers found, pickable, size window px)) of feeder image ``image`` with the recipe as typed."""
        from cell.plan import plan_for_cell
        from vision.identify import identify
        from vision.imageio import encode_image, read_gray
        from vision.overlay import draw_size_window

        if self.studio.cfg is None:
            raise InputError("preview", "the preview needs the cell's config and feeder camera")
        recipe = self._typed(name, fields)
        calibration = self.studio.app.hub.controller.vision.calibration
        params = plan_for_cell(recipe, self.studio.cfg, calibration).feeder_identify()
        gray = read_gray(self.studio.images.folder(name) / "feeder" / image)
        ident = identify(gray, params)
        png = encode_image(draw_size_window(gray, ident, params.size_px), ".png")
        return png, (len(ident.washers), len(ident.pickable), params.size_px)


def _inspection_png(result) -> bytes:
    from vision.imageio import encode_image
    from vision.overlay_inspection import draw_inspection

    return encode_image(draw_inspection(result.pixels, result.inspection), ".png")


def _inspection_text(result) -> str:
    """The inspection's outcome in words, and whether it agrees with the close-up's label row."""
    res = result.inspection
    kinds = sorted({d.kind for d in res.defects})
    verdict = "good" if res.verdict == "ok" else "defective" + (f" ({', '.join(kinds)})" if kinds else "")
    text = f"{verdict}: {res.tooth_count} teeth, {len(res.notches_deg)} notches at {result.px_per_mm:g} px/mm"
    if result.passed:
        labelled = any(c.expected is not None for c in result.checks)
        return text + ("; agrees with its label" if labelled else "; no label row")
    return text + "; its label says otherwise: " + ", ".join(result.failures)


def _refused(fmt: str, status: int, message: str) -> Response:
    """A refusal as the caller reads it: JSON for ``inspection.json``, text for the image."""
    if fmt == "json":
        return JSONResponse({"ok": False, "message": message}, status)
    return PlainTextResponse(message, status)
