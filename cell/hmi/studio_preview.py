"""The Recipes area's live preview: a feeder image of the draft identified with the recipe as the form holds it
now (its geometry and vision fields, checked by the recipe's rules), drawn with the washers found, why each
is not pickable, and the size window to scale: a PNG made by the cell's own identification (the recipe's plan
on this cell, :func:`vision.identify.identify`) and :func:`vision.overlay.draw_size_window`.

A read: a GET with the fields in the query (nothing is written, so no form token), for an engineer's session.
"""

from __future__ import annotations

import asyncio

from starlette.requests import Request
from starlette.responses import PlainTextResponse, Response
from starlette.routing import Route

from cell.errors import InputError, RecipeError
from cell.recipe_form import check_form
from vision.errors import VisionInputError

#: The form fields a preview takes: those the identification reads.
PREVIEW_FIELDS = ("geometry.", "vision.")


class Preview:
    """The preview route of ``studio`` (a :class:`cell.hmi.studio.Studio`)."""

    def __init__(self, studio) -> None:
        self.studio = studio
        self.routes = [Route("/recipes/{name:str}/preview.png", self.preview, methods=["GET"])]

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

    def _draw(self, name: str, image: str, fields: dict[str, str]):
        """(PNG, (washers found, pickable, size window px)) of feeder image ``image`` with the recipe as typed."""
        from cell.plan import plan_for_cell
        from vision.identify import identify
        from vision.imageio import encode_image, read_gray
        from vision.overlay import draw_size_window

        if self.studio.cfg is None:
            raise InputError("preview", "the preview needs the cell's config and feeder camera")
        try:
            base = self.studio._load(name)
        except RecipeError as exc:
            raise InputError(name, exc.message) from None
        checked = check_form(base, fields)
        if checked.recipe is None:
            broken = "; ".join(checked.errors.values())
            raise InputError("form", f"{len(checked.errors)} field(s) break a rule: {broken}")
        calibration = self.studio.app.hub.controller.vision.calibration
        params = plan_for_cell(checked.recipe, self.studio.cfg, calibration).feeder_identify()
        gray = read_gray(self.studio.images.folder(name) / "feeder" / image)
        ident = identify(gray, params)
        png = encode_image(draw_size_window(gray, ident, params.size_px), ".png")
        return png, (len(ident.washers), len(ident.pickable), params.size_px)
