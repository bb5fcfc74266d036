"""The web HMI: a Starlette app served in a thread of its own (``cell.hmi.server``), off the runner's loop.

Pages are rendered on the server (Jinja2, autoescaped) from the PackTags snapshot of the hub; their live
parts are re-rendered and pushed by server-sent events (``/events``) whenever the hub says something changed.
The history pages (parts, alarms, lot report) read the trace DB read-only, in a worker thread.

Every command and operator action is a POST carrying the session's CSRF token, from the same origin, by an
operator; it goes to the hub, i.e. the runner's safe-point queue, with the source ``hmi:USER``. ``hub`` is a
:class:`~cell.hmi.bridge.HubBridge`: the hub's calls handed to the runner's loop.
"""

from __future__ import annotations

import asyncio
import json
import time
from pathlib import Path
from urllib.parse import parse_qs, quote

import structlog
from jinja2 import Environment, FileSystemLoader, select_autoescape
from markupsafe import Markup
from starlette.applications import Starlette
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from cell.auth import RIGHT_TEXT, LoginThrottle, Users, clip
from cell.core import operator_actions
from cell.core.packml import MODE_CHANGE_STATES, Command, UnitMode
from cell.hmi import drawings, physical
from cell.hmi.bridge import HubBridge
from cell.hmi.images import Pictures
from cell.hmi.limits import SECURITY_HEADERS, Bounded, Bounds
from cell.hmi.security import COOKIE, Sessions, csrf_ok, own_path, same_origin
from cell.hmi.shift import ShiftViews
from cell.hmi.studio import Studio, StudioSettings
from cell.report.production import build_report, part_cycle_times_s
from cell.trace import TraceDB, open_reader

log = structlog.get_logger("cell.hmi")

#: How the HMI's form carries each argument of an operator action (:mod:`cell.core.operator_actions`).
_FORM_ARGS = {
    "part_id": lambda form: form["part_id"],
    "there": lambda form: form.get("there") == "yes",
    "alarm_id": lambda form: int(form["alarm_id"]),
}
HERE = Path(__file__).resolve().parent
PAGES = ("overview", "cameras", "pallet", "parts", "alarms", "lot")
LIVE_PAGES = frozenset({"overview", "cameras", "pallet", "lot"})  # pages with a part pushed by /events
#: Live pages whose part reads the trace (rendered in a worker thread, never on the HMI's loop).
TRACE_LIVE_PAGES = frozenset({"lot"})
#: The minimum time between two pushes to one browser: a burst of changes is one re-render.
PUSH_INTERVAL_S = 0.2
HEADERS = SECURITY_HEADERS


class HmiApp:
    def __init__(
        self,
        hub: HubBridge,
        users: Users,
        *,
        db_path: Path,
        cell_id: str,
        session_timeout_s: float = 8 * 3600,
        bounds: Bounds | None = None,
        studio: StudioSettings | None = None,
        orders=None,
    ) -> None:
        self.hub = hub
        # a served cell's cell.hmi.orders.DeskBridge: the Lot page's order form and shift view, the MES API
        self.orders = orders
        self.shift_views = ShiftViews(db_path, cell_id) if orders is not None else None
        self.users = users
        self.db_path = Path(db_path)
        self.cell_id = cell_id  # the history pages read this cell's rows only: the DB may hold other cells'
        self.sessions = Sessions(session_timeout_s)
        self.logins = LoginThrottle()
        self.pictures = Pictures(hub.controller)
        self.env = Environment(
            loader=FileSystemLoader(HERE / "templates"),
            autoescape=select_autoescape(["html"]),
            trim_blocks=True,
        )
        self.env.globals.update(PAGES=PAGES, Command=Command, UnitMode=UnitMode, ACTIONS=physical.ACTIONS)
        self.env.filters["clock"] = lambda t: time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(t))
        self.studio = Studio(self, studio or StudioSettings())  # the engineer's Recipes area
        extra = []
        if orders is not None:
            from cell.hmi.orders import OrderRoutes

            extra = OrderRoutes(self, orders).routes()
        self.app = Starlette(
            routes=[
                *extra,
                Route("/login", self.login_page, methods=["GET"]),
                Route("/login", self.login, methods=["POST"]),
                Route("/logout", self.logout, methods=["POST"]),
                Route("/", self.page, methods=["GET"]),
                Route("/events", self.events, methods=["GET"]),
                Route("/api/packtags", self.api_packtags, methods=["GET"]),
                Route("/camera/{which:str}.jpg", self.camera, methods=["GET"]),
                Route("/parts/{part_id:str}", self.part_page, methods=["GET"]),
                Route("/command", self.command, methods=["POST"]),
                Route("/mode", self.mode, methods=["POST"]),
                Route("/action", self.action, methods=["POST"]),
                *self.studio.routes,
                Route("/{page:str}", self.page, methods=["GET"]),
                Mount("/static", StaticFiles(directory=HERE / "static"), name="static"),
            ]
        )
        # what is served: the app behind its bounds (the Recipes area's image uploads take a larger body)
        self.asgi = Bounded(self.app, bounds or Bounds(), upload_paths=self.studio.images.UPLOAD_PATHS)

    # ------------------------------------------------------------------ helpers
    def _session(self, request: Request):
        return self.sessions.get(request.cookies.get(COOKIE))

    def _html(self, name: str, status_code: int = 200, **ctx) -> HTMLResponse:
        return HTMLResponse(self.env.get_template(name).render(**ctx), status_code, headers=HEADERS)

    def _live_context(self, page: str, sess) -> dict:
        tags = self.hub.snapshot()
        ctx = {"tags": tags, "user": sess.user, "csrf": sess.csrf, "page": page}
        ctx["mode_states"] = ", ".join(s.label for s in sorted(MODE_CHANGE_STATES))
        if page == "overview":
            ctx["diagram"] = Markup(drawings.state_diagram(tags.state))
            ctx["progress_pct"] = min(100.0, 100.0 * tags.processed / max(1, tags.target_parts))
        elif page == "pallet":
            ctx["pallet_svg"] = Markup(
                drawings.pallet_map(
                    tags.pallet_rows,
                    tags.pallet_cols,
                    tags.pallet_occupied,
                    tags.pallet_uncertain,
                    pallet_id=tags.pallet_id,
                )
            )
            ctx["confirm"] = {
                a.name: a.question(
                    pallet=tags.pallet_id, parts=len(tags.pallet_occupied), bin_count=tags.reject_bin_count
                )
                for a in physical.ACTIONS
            }
        elif page == "cameras":
            c = self.hub.controller
            ctx["feeder_ref"] = self.pictures.label("feeder")
            ctx["closeup_part"] = self.pictures.label("closeup")
            ctx["feeder_view"] = c.last_feeder[1] if c.last_feeder is not None else None
            ctx["closeup_view"] = c.last_inspection[1] if c.last_inspection is not None else None
        elif page == "lot" and self.orders is not None:
            ctx["orders"] = self.orders.listing()
            ctx["shift"] = self.shift_views.view(ctx["orders"])
            ctx["progress_pct"] = min(100.0, 100.0 * tags.processed / max(1, tags.target_parts))
        return ctx

    def _render_live(self, page: str, sess) -> dict[str, str]:
        ctx = self._live_context(page, sess)
        out = {"status": self.env.get_template("_status.html").render(**ctx)}
        if page in LIVE_PAGES:
            out["live"] = self.env.get_template(f"_{page}_live.html").render(**ctx)
        return out

    async def _form(self, request: Request) -> dict[str, str]:
        body = (await request.body()).decode("utf-8", "replace")
        return {k: v[-1] for k, v in parse_qs(body, keep_blank_values=True).items()}

    async def _authorised_post(self, request: Request, *, right: str = "command"):
        """(session, form) of a POST allowed to change something, or a refusal response. ``right``: what the
        user's role must allow (:data:`cell.auth.RIGHTS`): ``command`` the cell, ``order`` (queue or cancel an
        order), ``author`` recipes (an engineer's)."""
        sess = self._session(request)
        form = await self._form(request)
        if not same_origin(request.headers, request.headers.get("host")):
            return None, form, self._reply(request, 403, "refused: cross-site request")
        if sess is None:
            return None, form, self._reply(request, 401, "refused: log in first")
        if not csrf_ok(sess, form.get("csrf")):
            return (
                None,
                form,
                self._reply(request, 403, "refused: stale or missing form token; reload the page"),
            )
        if not sess.user.may(right):
            what = RIGHT_TEXT[right][1]
            return (
                None,
                form,
                self._reply(request, 403, f"refused: {sess.user.name} is {sess.user.role}: {what}"),
            )
        return sess, form, None

    def _reply(self, request: Request, status: int, message: str) -> Response:
        """A fetch() from the page gets JSON; a plain form post goes back to its page with the message."""
        if request.headers.get("x-requested-with") == "hmi":
            return JSONResponse({"ok": status < 400, "message": message}, status, headers=HEADERS)
        path = own_path(request.headers.get("referer"), (*PAGES, "recipes"))
        return RedirectResponse(f"{path}?msg={quote(message)}", 303, headers=HEADERS)

    # ------------------------------------------------------------------ login
    async def login_page(self, request: Request) -> Response:
        return self._html("login.html", msg=request.query_params.get("msg"), configured=bool(self.users))

    async def login(self, request: Request) -> Response:
        form = await self._form(request)
        if not same_origin(request.headers, request.headers.get("host")):
            return self._html(
                "login.html", 403, msg="refused: cross-site request", configured=bool(self.users)
            )
        name, client = form.get("user"), request.client.host if request.client else None
        wait_s = self.logins.locked(name, client)
        if wait_s > 0:
            msg = f"too many failed logins: try again in {wait_s:.0f} s"
            return self._html("login.html", 429, msg=msg, configured=bool(self.users))
        user = await asyncio.to_thread(self.users.check, name, form.get("password"))
        if user is None:
            log.warning("hmi.login_failed", user=clip(name), client=client)
            for key in self.logins.failed(name, client):
                log.warning("hmi.login_locked", key=key, lockout_s=self.logins.lockout_s)
            return self._html("login.html", 401, msg="wrong user or password", configured=bool(self.users))
        self.logins.succeeded(name)
        sid = self.sessions.create(user)
        log.info("hmi.login", user=user.name, role=user.role)
        resp = RedirectResponse("/", 303, headers=HEADERS)
        resp.set_cookie(COOKIE, sid, httponly=True, samesite="strict", path="/")
        return resp

    async def logout(self, request: Request) -> Response:
        # The session ends whatever the request carries: a logout that left it valid on the server would
        # leave a stolen cookie usable. (A cross-site logout is stopped by the SameSite=Strict cookie.)
        self.sessions.drop(request.cookies.get(COOKIE))
        resp = RedirectResponse("/login", 303, headers=HEADERS)
        resp.delete_cookie(COOKIE, path="/")
        return resp

    # ------------------------------------------------------------------ pages
    async def page(self, request: Request) -> Response:
        page = request.path_params.get("page", "overview")
        if page not in PAGES:
            return self._html("error.html", 404, msg=f"no page {page!r}")
        sess = self._session(request)
        if sess is None:
            return RedirectResponse("/login", 303)
        if page in TRACE_LIVE_PAGES:
            ctx = await asyncio.to_thread(self._live_context, page, sess)
        else:
            ctx = self._live_context(page, sess)
        ctx["msg"] = request.query_params.get("msg")
        if page == "parts":
            ctx["parts"] = await asyncio.to_thread(self._recent_parts)
        elif page == "alarms":
            ctx["alarms"] = await asyncio.to_thread(self._alarm_history)
        elif page == "lot":
            ctx.update(await asyncio.to_thread(self._lot_report))
        return self._html(f"{page}.html", **ctx)

    async def part_page(self, request: Request) -> Response:
        sess = self._session(request)
        if sess is None:
            return RedirectResponse("/login", 303)
        part_id = request.path_params["part_id"]
        record = await asyncio.to_thread(self._part_record, part_id)
        if record is None:
            return self._html("error.html", 404, msg=f"no part {part_id!r} in the trace")
        ctx = self._live_context("parts", sess) | record
        c = self.hub.controller
        ctx["closeup_is_last"] = c.last_inspection is not None and c.last_inspection[2] == part_id
        return self._html("part.html", **ctx)

    def _db(self) -> TraceDB | None:
        return open_reader(self.db_path, self.cell_id) if self.db_path.is_file() else None

    def _recent_parts(self, n: int = 50):
        db = self._db()
        if db is None:
            return []
        with db:
            return db.parts(self.hub.controller.settings.lot_id)[-n:][::-1]

    def _alarm_history(self):
        db = self._db()
        if db is None:
            return []
        with db:
            return db.alarms()[::-1][:200]

    def _part_record(self, part_id: str) -> dict | None:
        db = self._db()
        if db is None:
            return None
        with db:
            try:
                part = db.part(part_id)
            except Exception:  # noqa: BLE001 - TraceError: no such part
                return None
            steps = db.part_steps(part_id=part_id)
            alarms = [a for a in db.alarms(part.lot_id) if a.part_id == part_id]
        return {"part": part, "steps": steps, "part_alarms": alarms}

    def _lot_report(self) -> dict:
        lot = self.hub.controller.settings.lot_id
        db = self._db()
        if db is None:
            return {"report": None}
        with db:
            if lot not in {x.lot_id for x in db.lots()}:
                return {"report": None}
            cycles = [d for d, _ in part_cycle_times_s(db.part_steps(lot)).values()]
        report = build_report(self.db_path, lot, cell=self.cell_id)
        return {
            "report": report,
            "yield_svg": Markup(
                drawings.bar_chart(
                    [("good", report.good), ("reject", report.reject), ("lost", report.lost)], title="yield"
                )
            ),
            "pareto_svg": Markup(drawings.bar_chart(report.defect_pareto, title="defect Pareto")),
            "cycle_svg": Markup(drawings.histogram(cycles, title="part cycle times")),
            "states_svg": Markup(
                drawings.bar_chart(
                    [(k, round(v, 1)) for k, v in report.state_times_s.items() if v > 0],
                    unit=" s",
                    title="time per PackML state",
                )
            ),
        }

    # ------------------------------------------------------------------ live data
    async def events(self, request: Request) -> Response:
        sess = self._session(request)
        if sess is None:
            return Response("log in first", 401)
        page = request.query_params.get("page", "overview")
        if page not in (*PAGES, "recipes"):  # the Recipes area's pages get the status bar alone
            page = "overview"

        async def stream():
            version = -1
            while True:
                if await request.is_disconnected():
                    return
                version = await self.hub.wait(version, timeout_s=2.0)  # a timeout refreshes the times shown
                if page in TRACE_LIVE_PAGES:
                    parts = await asyncio.to_thread(self._render_live, page, sess)
                else:
                    parts = self._render_live(page, sess)
                data = json.dumps(parts)
                yield f"data: {data}\n\n"
                await asyncio.sleep(PUSH_INTERVAL_S)

        return StreamingResponse(
            stream(), media_type="text/event-stream", headers={**HEADERS, "X-Accel-Buffering": "no"}
        )

    async def api_packtags(self, request: Request) -> Response:
        if self._session(request) is None:
            return JSONResponse({"error": "log in first"}, 401)
        return JSONResponse(self.hub.snapshot().to_dict(), headers=HEADERS)

    async def camera(self, request: Request) -> Response:
        if self._session(request) is None:
            return Response("log in first", 401)
        which = request.path_params["which"]
        if which not in ("feeder", "closeup"):
            return Response("no such camera", 404)
        data = await self.pictures.jpeg(which)
        if data is None:
            return Response("no image yet", 404)
        return Response(data, media_type="image/jpeg", headers={"Cache-Control": "no-store"})

    # ------------------------------------------------------------------ commands
    async def command(self, request: Request) -> Response:
        sess, form, refusal = await self._authorised_post(request)
        if refusal is not None:
            return refusal
        try:
            cmd = Command.parse(form.get("cmd", ""))
        except ValueError as exc:
            return self._reply(request, 400, str(exc))
        reason = await self.hub.command(cmd, f"hmi:{sess.user.name}")
        return self._outcome(request, reason, f"{cmd.label}: done")

    def _outcome(self, request: Request, reason: str | None, done_text: str) -> Response:
        """The reply to a command the hub took (200 with ``done_text``) or refused (409 with its reason)."""
        return self._reply(request, 409 if reason else 200, f"refused: {reason}" if reason else done_text)

    async def mode(self, request: Request) -> Response:
        sess, form, refusal = await self._authorised_post(request)
        if refusal is not None:
            return refusal
        try:
            mode = UnitMode[form.get("mode", "").upper()]
        except KeyError:
            return self._reply(request, 400, f"unknown unit mode {form.get('mode')!r}")
        reason = await self.hub.command(mode, f"hmi:{sess.user.name}")
        return self._outcome(request, reason, f"mode {mode.label}")

    async def action(self, request: Request) -> Response:
        sess, form, refusal = await self._authorised_post(request)
        if refusal is not None:
            return refusal
        what, source = form.get("action", ""), f"hmi:{sess.user.name}"
        if physical.needs_confirmation(what, form):
            return self._reply(
                request, 400, f"refused: {what} needs the operator's confirmation (confirmed=yes)"
            )
        action = operator_actions.BY_NAME.get(what)
        if action is None or "hmi" not in action.who:
            return self._reply(request, 400, f"unknown action {what!r}")
        try:
            self.hub.physical(what, source, *(_FORM_ARGS[name](form) for name in action.carries))
        except (KeyError, ValueError) as exc:
            return self._reply(request, 400, f"bad {what} request: {exc}")
        return self._reply(request, 202, f"{what}: passed to the cell (acted on at its next safe point)")
