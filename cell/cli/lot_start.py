"""`cell lot start` and `cell lot cancel`: queue or cancel a production order on the running `cell serve` of a
cell, through its MES API."""

from __future__ import annotations

import argparse
import base64
import getpass
import json
import os
import sys
import urllib.error
import urllib.request

from cell.cli import argtypes as num
from cell.errors import InputError

PASSWORD_ENV = "CELL_PASSWORD"
EXIT_NO_SERVICE = 1


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", default="sim", help="the cell config (for hmi.listen)")
    p.add_argument("--url", help="the service's HMI address (default: http://<hmi.listen>/)")
    p.add_argument("--user", default=os.environ.get("USER", "operator"), help="an operator of the HMI")


def register_start(ss) -> None:
    p = ss.add_parser(
        "start",
        help="queue a production order on the running cell serve (its MES API)",
        description="Queue an order (lot id, recipe, quantity) on the cell's running `cell serve`, at its HMI "
        f"address (the config's hmi.listen, or --url). The password is read from ${PASSWORD_ENV}, else asked. "
        "Exit codes: 0 queued; 1 no service answers; 2 the order was refused (the field and why).",
    )
    _common(p)
    p.add_argument("--lot", required=True, type=num.lot_id, help="lot id")
    p.add_argument(
        "--recipe",
        required=True,
        help="a qualified recipe of the cell: NAME (its newest approved version) or NAME@VERSION",
    )
    p.add_argument("--quantity", required=True, type=num.positive_int(), help="parts to make")
    p.add_argument("--due", type=float, metavar="EPOCH_S", help="due time (epoch seconds)")
    p.add_argument("--note", default="", help="operator note")
    p.set_defaults(func=cmd_start)


def register_cancel(ss) -> None:
    p = ss.add_parser(
        "cancel",
        help="cancel a queued production order on the running cell serve (its MES API), saying why",
        description="Cancel the queued order of lot LOT on the cell's running `cell serve`; who, when and why are "
        "kept with the order. A running lot is not cancelled: stop or abort it with the PackML commands (HMI, "
        f"console, PLC). The password is read from ${PASSWORD_ENV}, else asked. Exit codes: 0 cancelled; 1 no "
        "service answers; 2 refused (no such queued order, the order is running or ended, no reason).",
    )
    _common(p)
    p.add_argument("lot", metavar="LOT", type=num.lot_id, help="the lot id of the order")
    p.add_argument("--reason", required=True, help="why the order is cancelled (kept with it)")
    p.set_defaults(func=cmd_cancel)


def _base_url(args: argparse.Namespace) -> str:
    if args.url is not None:
        return args.url.rstrip("/")
    from cell.config import load_config

    cfg, _ = load_config(args.config)
    host, port = cfg.hmi.host_port
    return f"http://{host}:{port}"


def _password(args: argparse.Namespace) -> str:
    password = os.environ.get(PASSWORD_ENV)
    if password is None:
        if not sys.stdin.isatty():
            raise InputError("--user", f"no password: set ${PASSWORD_ENV}")
        password = getpass.getpass(f"password of {args.user}: ")
    return password


class NoService(Exception):
    """No `cell serve` answers at the address."""


def call(url: str, method: str, user: str, password: str, body: dict | None = None) -> tuple[int, dict]:
    """One MES API request (HTTP Basic): (status, the JSON reply); :class:`NoService` when nothing answers."""
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(url, data=data, method=method)
    token = base64.b64encode(f"{user}:{password}".encode()).decode()
    req.add_header("Authorization", f"Basic {token}")
    req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=15) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as exc:
        raw = exc.read() or b"{}"
        try:
            return exc.code, json.loads(raw)
        except json.JSONDecodeError:
            return exc.code, {"error": f"HTTP {exc.code}: {raw[:200].decode('utf-8', 'replace')}"}
    except (urllib.error.URLError, OSError) as exc:
        raise NoService(str(getattr(exc, "reason", exc))) from None


def cmd_start(args: argparse.Namespace) -> int:
    base = _base_url(args)
    name, at, version = args.recipe.partition("@")  # the API takes NAME and recipe_version apart
    body = {"lot_id": args.lot, "recipe": name, "quantity": args.quantity, "note": args.note}
    if at:
        body["recipe_version"] = int(version) if version.isdigit() else version
    if args.due is not None:
        body["due_t"] = args.due
    try:
        status, reply = call(base + "/api/orders", "POST", args.user, _password(args), body)
    except NoService as exc:
        print(f"no cell serve answers at {base}/: {exc}", file=sys.stderr)
        return EXIT_NO_SERVICE
    if status >= 400:
        field = reply.get("field")
        option = {"lot_id": "--lot", "recipe_version": "--recipe"}.get(field, f"--{field}" if field else base)
        raise InputError(option, reply.get("error", f"HTTP {status}"))
    print(
        f"order {reply['order_id']} queued: lot {reply['lot_id']}, {reply['quantity']} x {reply['recipe_label']}"
    )
    return 0


def cmd_cancel(args: argparse.Namespace) -> int:
    base = _base_url(args)
    password = _password(args)
    try:
        status, listing = call(base + "/api/orders", "GET", args.user, password)
        if status >= 400:
            raise InputError("--user", listing.get("error", f"HTTP {status}"))
        shown = ([listing["running"]] if listing["running"] else []) + listing["queue"] + listing["recent"]
        order = next((o for o in shown if o["lot_id"] == args.lot), None)
        if order is None:
            raise InputError(
                args.lot, f"no order of lot {args.lot} is queued, running or recent on this cell"
            )
        url = f"{base}/api/orders/{order['order_id']}/cancel"
        status, reply = call(url, "POST", args.user, password, {"reason": args.reason})
    except NoService as exc:
        print(f"no cell serve answers at {base}/: {exc}", file=sys.stderr)
        return EXIT_NO_SERVICE
    if status >= 400:
        field = reply.get("field")
        raise InputError("--reason" if field == "reason" else args.lot, reply.get("error", f"HTTP {status}"))
    print(
        f"order {reply['order_id']} cancelled: lot {reply['lot_id']} (by {reply['cancelled_by']}: {reply['reason']})"
    )
    return 0


__all__ = ["call", "cmd_cancel", "cmd_start", "register_cancel", "register_start"]
