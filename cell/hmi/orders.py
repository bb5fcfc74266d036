"""Production orders on the web: the Lot page's order form and cancel buttons (an operator's session), and the
MES API (HTTP Basic with the HMI's users: JSON at ``/api/orders``, an order cancelled by ``DELETE
/api/orders/{id}`` or ``POST /api/orders/{id}/cancel``, described by OpenAPI at ``/api/openapi.json``), and the
service's health at ``/health``. Who may order and cancel is the ``order`` right of :data:`cell.auth.RIGHTS`.
Served by the HMI app of a served cell (``cell serve``); every order goes to the service's
:class:`~cell.service.OrderDesk` on the runner's loop through :class:`DeskBridge`."""

from __future__ import annotations

import asyncio
import base64
import binascii
import json

from starlette.requests import Request
from starlette.responses import JSONResponse, Response
from starlette.routing import Route

from cell.auth import RIGHT_TEXT
from cell.hmi.limits import SECURITY_HEADERS
from cell.orders import LOT_ID, MAX_NOTE_CHARS, MAX_QUANTITY, OrderRefused

_CALL_TIMEOUT_S = 10.0


class DeskBridge:
    """The order desk as a web server's thread sees it: each call run on the runner's loop."""

    def __init__(self, desk, runner_loop: asyncio.AbstractEventLoop) -> None:
        self._desk = desk
        self._loop = runner_loop

    def _run(self, fn, *args):
        async def call():
            return fn(*args)

        return asyncio.run_coroutine_threadsafe(call(), self._loop).result(_CALL_TIMEOUT_S)

    def submit(self, raw: dict, source: str):
        # what is offered is read here, in the web server's thread: the runner's loop only checks and books
        return self._run(self._desk.submit, raw, source, self._desk.current_offer())

    def cancel(self, order_id: int, who: str, reason: str):
        return self._run(self._desk.cancel, order_id, who, reason)

    def listing(self) -> dict:
        """The book's listing and what an order may name (the offer read in this thread)."""
        return self._run(self._desk.listing, self._desk.current_offer())

    @property
    def recipes(self) -> tuple[str, ...]:
        return self._desk.recipes


def openapi(recipes: tuple[str, ...]) -> dict:
    """The MES API's OpenAPI 3.1 description (the recipes this cell may run are its enum)."""
    order_in = {
        "type": "object",
        "required": ["lot_id", "recipe", "quantity"],
        "properties": {
            "lot_id": {"type": "string", "pattern": f"^{LOT_ID.pattern}$"},
            "recipe": {
                "type": "string",
                "enum": list(recipes),
                "description": "a recipe of this cell; on a cell that takes approved versions only "
                "(orders.require_approved), its newest approved version unless recipe_version names one",
            },
            "recipe_version": {
                "type": ["integer", "null"],
                "minimum": 1,
                "description": "an approved version",
            },
            "quantity": {"type": "integer", "minimum": 1, "maximum": MAX_QUANTITY},
            "due_t": {"type": ["number", "null"], "description": "due time, epoch seconds"},
            "note": {"type": "string", "maxLength": MAX_NOTE_CHARS},
        },
        "additionalProperties": False,
    }
    order = {
        "type": "object",
        "properties": {
            **order_in["properties"],
            "order_id": {"type": "integer"},
            "source": {"type": "string"},
            "state": {"type": "string", "enum": ["queued", "running", "complete", "refused", "cancelled"]},
            "reason": {"type": ["string", "null"]},
            "t_created": {"type": "number"},
            "t_started": {"type": ["number", "null"]},
            "t_ended": {"type": ["number", "null"]},
            "changeover_s": {"type": ["number", "null"]},
            "recipe_label": {"type": "string", "description": "NAME@VERSION, or NAME"},
            "cancelled_by": {"type": ["string", "null"]},
        },
    }
    refusal = {"type": "object", "properties": {"error": {"type": "string"}, "field": {"type": "string"}}}
    cancel_in = {
        "type": "object",
        "required": ["reason"],
        "properties": {"reason": {"type": "string", "minLength": 1, "maxLength": MAX_NOTE_CHARS}},
        "additionalProperties": False,
    }
    order_id = {"name": "order_id", "in": "path", "required": True, "schema": {"type": "integer"}}
    cancel_responses = {
        "200": {
            "description": "cancelled (who, when and why kept with the order)",
            "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Order"}}},
        },
        "400": {"description": "no reason given", "content": _json_ref("Refusal")},
        "401": {"description": "no or wrong credentials"},
        "403": {"description": "a viewer may not cancel"},
        "404": {"description": "no such order", "content": _json_ref("Refusal")},
        "409": {
            "description": "not queued: a running order is stopped or aborted with the PackML commands, an "
            "ended one stays as it ended",
            "content": _json_ref("Refusal"),
        },
    }
    return {
        "openapi": "3.1.0",
        "info": {"title": "washer cell production orders", "version": "1"},
        "components": {
            "securitySchemes": {"basic": {"type": "http", "scheme": "basic"}},
            "schemas": {"OrderIn": order_in, "Order": order, "Refusal": refusal, "CancelIn": cancel_in},
        },
        "security": [{"basic": []}],
        "paths": {
            "/api/orders": {
                "get": {
                    "operationId": "listOrders",
                    "responses": {"200": {"description": "running, queued and recent orders"}},
                },
                "post": {
                    "operationId": "createOrder",
                    "requestBody": {
                        "required": True,
                        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/OrderIn"}}},
                    },
                    "responses": {
                        "201": {
                            "description": "queued",
                            "content": {
                                "application/json": {"schema": {"$ref": "#/components/schemas/Order"}}
                            },
                        },
                        "400": {
                            "description": "refused: the field and why",
                            "content": {
                                "application/json": {"schema": {"$ref": "#/components/schemas/Refusal"}}
                            },
                        },
                        "401": {"description": "no or wrong credentials"},
                        "403": {"description": "a viewer may not order"},
                    },
                },
            },
            "/api/orders/{order_id}": {
                "delete": {
                    "operationId": "deleteOrder",
                    "description": "cancel a queued order; the reason as ?reason=... or a CancelIn body",
                    "parameters": [
                        order_id,
                        {"name": "reason", "in": "query", "required": False, "schema": {"type": "string"}},
                    ],
                    "responses": cancel_responses,
                },
            },
            "/api/orders/{order_id}/cancel": {
                "post": {
                    "operationId": "cancelOrder",
                    "description": "cancel a queued order",
                    "parameters": [order_id],
                    "requestBody": {"required": True, "content": _json_ref("CancelIn")},
                    "responses": cancel_responses,
                },
            },
            "/health": {
                "get": {"operationId": "health", "security": [], "responses": {"200": {"description": "up"}}}
            },
        },
    }


def _json_ref(schema: str) -> dict:
    return {"application/json": {"schema": {"$ref": f"#/components/schemas/{schema}"}}}


#: The HTTP status of each refused field of a cancellation.
CANCEL_STATUS = {"order_id": 404, "state": 409, "reason": 400}


class OrderRoutes:
    """The routes of orders on an :class:`~cell.hmi.app.HmiApp` (``app``) of a served cell."""

    def __init__(self, app, desk: DeskBridge) -> None:
        self.app = app
        self.desk = desk

    def routes(self) -> list[Route]:
        return [
            Route("/orders", self.form_post, methods=["POST"]),
            Route("/orders/{order_id:int}/cancel", self.form_cancel, methods=["POST"]),
            Route("/api/orders", self.api_list, methods=["GET"]),
            Route("/api/orders", self.api_post, methods=["POST"]),
            Route("/api/orders/{order_id:int}", self.api_cancel, methods=["DELETE"]),
            Route("/api/orders/{order_id:int}/cancel", self.api_cancel, methods=["POST"]),
            Route("/api/openapi.json", self.api_schema, methods=["GET"]),
            Route("/health", self.health, methods=["GET"]),
        ]

    async def form_post(self, request: Request) -> Response:
        sess, form, refusal = await self.app._authorised_post(request, right="order")
        if refusal is not None:
            return refusal
        try:
            order = await asyncio.to_thread(self.desk.submit, form, f"hmi:{sess.user.name}")
        except OrderRefused as exc:
            return self.app._reply(request, 400, f"refused: {exc}")
        return self.app._reply(request, 200, f"order {order.order_id} queued: lot {order.lot_id}")

    async def form_cancel(self, request: Request) -> Response:
        sess, form, refusal = await self.app._authorised_post(request, right="order")
        if refusal is not None:
            return refusal
        order_id = request.path_params["order_id"]
        try:
            order = await asyncio.to_thread(
                self.desk.cancel, order_id, f"hmi:{sess.user.name}", form.get("reason", "")
            )
        except OrderRefused as exc:
            return self.app._reply(request, CANCEL_STATUS.get(exc.field, 400), f"refused: {exc.reason}")
        return self.app._reply(request, 200, f"order {order.order_id} cancelled: lot {order.lot_id}")

    async def _api_user(self, request: Request):
        """The user of HTTP Basic credentials (the HMI's users), or None."""
        header = request.headers.get("authorization", "")
        if not header.lower().startswith("basic "):
            return None
        try:
            name, _, password = base64.b64decode(header[6:], validate=True).decode("utf-8").partition(":")
        except (binascii.Error, UnicodeDecodeError):
            return None
        client = request.client.host if request.client else None
        if self.app.logins.locked(name, client) > 0:
            return None
        user = await asyncio.to_thread(self.app.users.check, name, password)
        if user is None:
            self.app.logins.failed(name, client)
        return user

    def _json(self, body, status: int = 200) -> JSONResponse:
        return JSONResponse(body, status, headers=SECURITY_HEADERS)

    def _unauthorised(self) -> JSONResponse:
        resp = self._json({"error": "credentials needed (HTTP Basic, a user of the HMI)"}, 401)
        resp.headers["WWW-Authenticate"] = 'Basic realm="cell"'
        return resp

    async def api_list(self, request: Request) -> Response:
        if await self._api_user(request) is None and self.app._session(request) is None:
            return self._unauthorised()
        return self._json(await asyncio.to_thread(self.desk.listing))

    async def api_post(self, request: Request) -> Response:
        user = await self._api_user(request)
        if user is None:
            return self._unauthorised()
        if not user.may_order:
            return self._not_allowed(user)
        raw, refusal = await self._body(
            request, {"lot_id", "recipe", "recipe_version", "quantity", "due_t", "note"}
        )
        if refusal is not None:
            return refusal
        try:
            order = await asyncio.to_thread(self.desk.submit, raw, f"mes:{user.name}")
        except OrderRefused as exc:
            return self._json({"error": str(exc), "field": exc.field}, 400)
        return self._json(order.to_dict(), 201)

    def _not_allowed(self, user) -> JSONResponse:
        return self._json({"error": f"{user.name} is {user.role}: {RIGHT_TEXT['order'][1]}"}, 403)

    async def _body(self, request: Request, fields: set[str], *, empty_ok: bool = False):
        """(the JSON object of the body, None) or (None, a 400 reply naming what is wrong)."""
        body = await request.body()
        if empty_ok and not body.strip():
            return {}, None
        try:
            raw = json.loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            return None, self._json({"error": f"the body is not JSON: {exc}", "field": "body"}, 400)
        if not isinstance(raw, dict):
            return None, self._json({"error": "the body is not a JSON object", "field": "body"}, 400)
        unknown = set(raw) - fields
        if unknown:
            return None, self._json(
                {"error": f"unknown fields {sorted(unknown)}", "field": sorted(unknown)[0]}, 400
            )
        return raw, None

    async def api_cancel(self, request: Request) -> Response:
        """``DELETE /api/orders/{id}`` (reason in ``?reason=`` or the body) and ``POST .../cancel``."""
        user = await self._api_user(request)
        if user is None:
            return self._unauthorised()
        if not user.may_order:
            return self._not_allowed(user)
        raw, refusal = await self._body(request, {"reason"}, empty_ok=request.method == "DELETE")
        if refusal is not None:
            return refusal
        reason = raw.get("reason", request.query_params.get("reason", ""))
        try:
            order = await asyncio.to_thread(
                self.desk.cancel, request.path_params["order_id"], f"mes:{user.name}", str(reason)
            )
        except OrderRefused as exc:
            return self._json({"error": str(exc), "field": exc.field}, CANCEL_STATUS.get(exc.field, 400))
        return self._json(order.to_dict(), 200)

    async def api_schema(self, request: Request) -> Response:
        return self._json(openapi(self.desk.recipes))

    async def health(self, request: Request) -> Response:
        tags = await asyncio.to_thread(self.app.hub.snapshot)
        return self._json({"ok": True, "state": tags.state.label, "lot_id": tags.lot_id})
