"""Benchmark of memory with clients (`cell bench soak`): is the cell's RSS flat over a long lot while clients stay?

One lot on the in-process simulated cell (``cells/sim.yaml``, time scale 0, as ``cell bench lot``) with the
HMI and the OPC UA server served on loopback and two clients in processes of their own, so that their memory
is not the cell's: a logged-in HMI client reading the live stream (``/events``) the whole time, and a line
controller's OPC UA subscription by node-opcua (``tests/opcua_client/soak_subscribe.js``, a stack other than
the server's). The cell's RSS is sampled every ``sample_s`` seconds from a thread of its own (a busy runner
loop does not skew the curve). After the warm-up (the first ``warmup_pct`` % of the parts) the RSS must stay
within 5 % of its value at the warm-up's end, and the OPC UA session and subscription must still be up at the
lot's end.
"""

from __future__ import annotations

import asyncio
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
NODE_CLIENT = REPO / "tests" / "opcua_client"
FLAT_PCT = 5.0  # the target: RSS within this of its value at the warm-up's end


def rss_mb(pid: int | str = "self") -> float:
    """The resident set of process ``pid`` in MiB (Linux /proc)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def client_certificate(folder: Path, name: str = "washer-cell-soak") -> tuple[Path, Path]:
    """A self-signed OPC UA client certificate (PEM) and key, URI ``urn:washer-cell:node-opcua-check``, for
    the node-opcua clients of ``tests/opcua_client`` (made in ~0.1 s; node-opcua would take seconds)."""
    from asyncua.crypto.cert_gen import setup_self_signed_certificate
    from cryptography import x509
    from cryptography.hazmat.primitives.serialization import Encoding
    from cryptography.x509.oid import ExtendedKeyUsageOID

    key, der = folder / "client-key.pem", folder / "client-cert.der"
    asyncio.run(
        setup_self_signed_certificate(
            key, der, "urn:washer-cell:node-opcua-check", "localhost", [ExtendedKeyUsageOID.CLIENT_AUTH],
            {"commonName": name},
        )
    )  # fmt: skip
    pem = folder / "client-cert.pem"
    pem.write_bytes(x509.load_der_x509_certificate(der.read_bytes()).public_bytes(Encoding.PEM))
    return pem, key


def summarise(curve: list[tuple[float, int, float]], parts: int, warmup_pct: float) -> dict:
    """The curve's numbers: RSS at the warm-up's end (the first sample at or past ``warmup_pct`` % of the
    parts), its highest and last value after it, and the growth in % of the warm value."""
    warm_parts = max(1, round(parts * warmup_pct / 100))
    after = [c for c in curve if c[1] >= warm_parts]
    out: dict = {"warmup_parts": warm_parts, "samples": len(curve)}
    if curve:
        out["rss_start_mb"] = round(curve[0][2], 1)
    if len(after) < 2:
        out["flat"] = None  # too short a run to judge
        return out
    warm = after[0][2]
    peak = max(c[2] for c in after)
    low = min(c[2] for c in after)
    out |= {
        "rss_warm_mb": round(warm, 1),
        "rss_max_after_warmup_mb": round(peak, 1),
        "rss_min_after_warmup_mb": round(low, 1),
        "rss_end_mb": round(after[-1][2], 1),
        "growth_pct": round((peak - warm) / warm * 100, 2),
        "end_growth_pct": round((after[-1][2] - warm) / warm * 100, 2),
    }
    out["flat"] = out["growth_pct"] <= FLAT_PCT
    return out


def run_soak_bench(
    parts: int = 2000,
    sample_s: float = 5.0,
    warmup_pct: float = 10.0,
    seed: int | None = None,
    progress=None,
) -> dict:
    from cell.config import load_config
    from cell.logs import configure_logging
    from cell.recipe import load_recipe
    from cell.servers import Listen, operator_servers
    from cell.session import open_session

    node = shutil.which("node")
    if node is None or not (NODE_CLIENT / "node_modules" / "node-opcua-client").is_dir():
        raise RuntimeError("needs node and tests/opcua_client/node_modules (sh scripts/setup.sh)")
    say = progress or (lambda text: None)
    configure_logging(os.devnull, level="warning")
    curve: list[tuple[float, int, float]] = []
    with tempfile.TemporaryDirectory() as tmp:
        cfg, path = load_config("sim")
        opcua = cfg.opcua.model_copy(update={"certificate_dir": str(Path(tmp) / "pki")})
        cfg = cfg.model_copy(update={"opcua": opcua})
        cert, key = client_certificate(Path(tmp))
        s = open_session(
            cfg,
            path,
            load_recipe("ka-real"),
            db_path=Path(tmp) / "soak.db",
            lot_id="BENCH-SOAK",
            parts=parts,
            seed=seed,
            time_scale=0.0,
        )
        c = s.controller
        stop = threading.Event()
        t0 = time.monotonic()

        def sample() -> None:
            while True:
                curve.append((round(time.monotonic() - t0, 1), c.stats.parts_done, rss_mb()))
                if len(curve) % 12 == 1:
                    say(f"t={curve[-1][0]:.0f} s parts={curve[-1][1]} rss={curve[-1][2]:.1f} MiB")
                if stop.wait(sample_s):
                    return

        async def lot() -> tuple:
            listen = Listen(hmi="127.0.0.1:0", opcua="127.0.0.1:0")
            async with operator_servers(s, listen) as served:
                sub = subprocess.Popen(
                    [node, str(NODE_CLIENT / "soak_subscribe.js"), str(cert), str(key), served.urls["opcua"]],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    text=True,
                )
                hmi = subprocess.Popen(
                    [sys.executable, "-m", "cell.bench.soak", "hmi-client", served.urls["hmi"]],
                    stdin=subprocess.PIPE,
                    stdout=subprocess.PIPE,
                    text=True,
                )
                opc_first = await asyncio.to_thread(_subscribed, sub)  # the lot starts once it is up
                sampler = threading.Thread(target=sample, name="soak-rss", daemon=True)
                sampler.start()
                try:
                    final = await s.run_unattended()  # the lot also ends where it needs an operator
                finally:
                    stop.set()
                    sampler.join()
                # in threads: the servers on this loop answer the clients' goodbyes (closing the session)
                opc, hmi_out = await asyncio.gather(
                    asyncio.to_thread(_last_line, sub), asyncio.to_thread(_last_line, hmi)
                )
                opc["first_report"] = {k: opc_first.get(k) for k in ("t_s", "session_up", "subscription_up")}
                return final, opc, hmi_out

        final, opc, hmi_out = asyncio.run(lot())
        total_s = time.monotonic() - t0
    result: dict = {
        "parts": parts,
        "parts_done": c.stats.parts_done,
        "end_state": final.label,
        "total_s": round(total_s, 1),
        "sample_s": sample_s,
    }
    result |= summarise(curve, parts, warmup_pct)
    result["opcua"] = {
        "session_up_at_end": opc.get("session_up"),
        "subscription_up_at_end": opc.get("subscription_up"),
        "notifications": opc.get("notifications"),
        "keepalives": opc.get("keepalives"),
        "events": opc.get("events"),
    }
    result["hmi"] = hmi_out
    result["curve"] = [list(p) for p in curve]  # [t_s, parts done, RSS MiB]
    return result


def _subscribed(proc: subprocess.Popen) -> dict:
    """The subscriber's first report with its subscription up (or its last, if it gave up first)."""
    report: dict = {}
    for line in proc.stdout:
        if not line.startswith("{"):
            continue  # node-opcua's own warnings share the client's stdout with its JSON reports
        report = json.loads(line)
        if report.get("subscription_up") or report.get("final"):
            break
    return report


def _last_line(proc: subprocess.Popen) -> dict:
    """Close the client's stdin (its cue to report and leave) and read its last JSON line."""
    try:
        out, _ = proc.communicate("", timeout=30)
    except subprocess.TimeoutExpired:
        proc.kill()
        out, _ = proc.communicate()
    lines = [ln for ln in out.splitlines() if ln.startswith("{")]
    return json.loads(lines[-1]) if lines else {"error": f"no report (exit {proc.returncode})"}


# ---------------------------------------------------------------------------------------------- HMI client
def hmi_client(url: str, user: str = "viewer", password: str = "viewer") -> dict:
    """Log in and read ``/events`` until stdin closes; reconnect when the stream ends. Returns the counts."""
    host, port = url.split("//")[1].rstrip("/").split(":")
    done = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), done.set()), daemon=True).start()
    out = {"events": 0, "bytes": 0, "streams": 0, "login": None}
    body = f"user={user}&password={password}".encode()
    with socket.create_connection((host, int(port)), timeout=60) as s:
        s.sendall(
            f"POST /login HTTP/1.1\r\nHost: {host}:{port}\r\nContent-Type: application/x-www-form-urlencoded\r\n"
            f"Content-Length: {len(body)}\r\nConnection: close\r\n\r\n".encode()
            + body
        )
        reply = b""
        while b"\r\n\r\n" not in reply:
            chunk = s.recv(4096)
            if not chunk:
                break
            reply += chunk
    head = reply.split(b"\r\n\r\n")[0].decode("latin-1")
    out["login"] = head.split("\r\n")[0]
    cookie = next(
        ln.split(":", 1)[1].split(";")[0].strip()
        for ln in head.split("\r\n")
        if ln.lower().startswith("set-cookie")
    )
    while not done.is_set():
        out["streams"] += 1
        with socket.create_connection((host, int(port)), timeout=30) as s:
            s.settimeout(1.0)  # wakes now and then to see whether stdin has closed
            s.sendall(
                f"GET /events?page=overview HTTP/1.1\r\nHost: {host}:{port}\r\nCookie: {cookie}\r\n\r\n".encode()
            )
            while not done.is_set():
                try:
                    chunk = s.recv(65536)
                except TimeoutError:
                    continue
                if not chunk:
                    break  # the stream ended: open it again
                out["bytes"] += len(chunk)
                out["events"] += chunk.count(b"data: ")
    return out


if (
    __name__ == "__main__"
):  # the HMI client, in a process of its own: python -m cell.bench.soak hmi-client URL
    if sys.argv[1:2] == ["hmi-client"]:
        print(json.dumps(hmi_client(sys.argv[2])), flush=True)
