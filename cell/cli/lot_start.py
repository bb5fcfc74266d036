"""`cell lot start`: queue a production order on the running `cell serve` of a cell, through its MES API."""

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


def register_start(ss) -> None:
    p = ss.add_parser(
        "start",
        help="queue a production order on the running cell serve (its MES API)",
        description="Queue an order (lot id, recipe, quantity) on the cell's running `cell serve`, at its HMI "
        f"address (the config's hmi.listen, or --url). The password is read from ${PASSWORD_ENV}, else asked. "
        "Exit codes: 0 queued; 1 no service answers; 2 the order was refused (the field and why).",
    )
    p.add_argument("--config", metavar="FILE", default="sim", help="the cell config (for hmi.listen)")
    p.add_argument("--url", help="the service's HMI address (default: http://<hmi.listen>/)")
    p.add_argument("--lot", required=True, type=num.lot_id, help="lot id")
    p.add_argument("--recipe", required=True, help="a qualified recipe of the cell")
    p.add_argument("--quantity", required=True, type=num.positive_int(), help="parts to make")
    p.add_argument("--due", type=float, metavar="EPOCH_S", help="due time (epoch seconds)")
    p.add_argument("--note", default="", help="operator note")
    p.add_argument("--user", default=os.environ.get("USER", "operator"), help="an operator of the HMI")
    p.set_defaults(func=cmd_start)


def cmd_start(args: argparse.Namespace) -> int:
    url = args.url
    if url is None:
        from cell.config import load_config

        cfg, _ = load_config(args.config)
        host, port = cfg.hmi.host_port
        url = f"http://{host}:{port}/"
    password = os.environ.get(PASSWORD_ENV)
    if password is None:
        if not sys.stdin.isatty():
            raise InputError("--user", f"no password: set ${PASSWORD_ENV}")
        password = getpass.getpass(f"password of {args.user}: ")
    body = {"lot_id": args.lot, "recipe": args.recipe, "quantity": args.quantity, "note": args.note}
    if args.due is not None:
        body["due_t"] = args.due
    req = urllib.request.Request(
        url.rstrip("/") + "/api/orders", data=json.dumps(body).encode(), method="POST"
    )
    token = base64.b64encode(f"{args.user}:{password}".encode()).decode()
    req.add_header("Authorization", f"Basic {token}")
    req.add_header("Content-Type", "application/json")
    try:
        with urllib.request.urlopen(req, timeout=15) as r:
            order = json.loads(r.read())
    except urllib.error.HTTPError as exc:
        reply = json.loads(exc.read() or b"{}")
        field = reply.get("field")
        raise InputError(
            f"--{field.replace('_id', '')}" if field else url, reply.get("error", str(exc))
        ) from None
    except (urllib.error.URLError, OSError) as exc:
        print(f"no cell serve answers at {url}: {getattr(exc, 'reason', exc)}", file=sys.stderr)
        return 1
    print(f"order {order['order_id']} queued: lot {order['lot_id']}, {order['quantity']} x {order['recipe']}")
    return 0
