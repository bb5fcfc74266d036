"""Measurements of the interlocks and the HMI under hostile conditions, over the wire (run once for a report;
the suite holds cheap versions). Run inside a private network namespace, as tests/test_interlocks.py does:

    unshare --net -- sh -c 'ip link set lo up && ip addr add 127.0.0.2/8 dev lo && exec "$@"' sh \\
        .venv/bin/python tests/wire_hostile_scenario.py doors N CONFIG OUTDIR
    ... tests/wire_hostile_scenario.py posts CONFIG OUTDIR

``doors N``: N guard-door openings at random instants of one lot; every motion request line the V+ adapter
writes is time-stamped, and each opening is time-stamped when the I/O simulator has confirmed it. Prints the
motions written more than 20 ms after a confirmed opening (must be 0) and the reaction times.

``posts`` (``posts-control``: the same without the uploads, for the RSS baseline): during a lot with the HMI served, three clients in another process each POST 200 MB to ``/login``;
meanwhile the door opens. Prints each client's time to its answer and the status, the cell process's RSS
before and at its peak, and the time from the opening to the DOOR_OPEN alarm and to Held.
"""

from __future__ import annotations

import asyncio
import json
import random
import subprocess
import sys
import time
from pathlib import Path

import yaml
from wire_interlocks_scenario import _until  # tests/ is this script's folder

from cell.config import load_config
from cell.core.packml import Command, State
from cell.logs import configure_logging
from cell.recipe import load_recipe
from cell.servers import Listen, operator_servers
from cell.session import open_session
from cell.sim.wire_cell import WireSim

MOTION_SKILLS = ("move_to", "moves_to", "appro", "depart", "move_rel_tool", "move_rel_world")
MOTION_SKILLS += ("move_joints", "move_rel_joints", "movehome", "gripper_open", "gripper_close")


def _rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def _record_motion_writes(robot) -> list[tuple[float, str]]:
    """Time-stamp every motion request line the V+ adapter writes (wall time just before the write)."""
    writes: list[tuple[float, str]] = []
    transport = robot._transport
    original = transport.write_line

    async def write_line(line: str) -> None:
        parts = line.split(":")  # ID:skill[:args]
        if len(parts) > 1 and parts[1] in MOTION_SKILLS:
            writes.append((time.time(), parts[1]))
        await original(line)

    transport.write_line = write_line
    return writes


async def _doors(sim: WireSim, c, n: int, out: dict) -> None:
    ctl = asyncio.to_thread
    rng = random.Random(19)
    openings = []
    await _until(lambda: c.state == State.EXECUTE, 60, "Execute")
    for _ in range(n):
        await asyncio.sleep(rng.uniform(0.05, 0.8))
        if c.state != State.EXECUTE:
            break
        t_sent = time.time()
        await ctl(sim.control, "io", "door open")
        t_open = time.time()  # the simulator has confirmed: the door is open from here on at the latest
        # Held at the next safe point; a step that fails meanwhile (a camera timeout under load) aborts
        await _until(lambda: c.state in (State.HELD, State.ABORTED), 10, "Held")
        openings.append({"t_sent": t_sent, "t_open": t_open, "t_held": time.time(), "state": c.state.label})
        await asyncio.sleep(0.1)
        openings[-1]["t_close"] = time.time()  # the door is open until at least here
        await ctl(sim.control, "io", "door closed")
        await asyncio.sleep(0.05)
        if c.state == State.ABORTED:
            for cmd, state in ((Command.CLEAR, State.STOPPED), (Command.RESET, State.IDLE)):
                await asyncio.wait_for(c.send(cmd), 10)
                await _until(lambda state=state: c.state == state, 30, state.label)
            await asyncio.wait_for(c.send(Command.START), 10)
        else:
            await asyncio.wait_for(c.send(Command.UNHOLD), 10)
        await _until(lambda: c.state in (State.EXECUTE, State.COMPLETE), 10, "Execute again")
    out["openings"] = openings


async def _posts(sim: WireSim, c, url: str, out: dict) -> None:
    ctl = asyncio.to_thread
    await _until(lambda: c.state == State.EXECUTE and c.stats.parts_done >= 1, 60, "a lot under way")
    out["rss_before_mb"] = _rss_mb()
    role = "client" if out["mode"] == "posts" else "idle"  # idle: the same lot and door, no uploads (control)
    client = subprocess.Popen([sys.executable, __file__, role, url], stdout=subprocess.PIPE, text=True)
    assert (await ctl(client.stdout.readline)).strip() == "sending"  # the uploads are under way
    peak = out["rss_before_mb"]
    await asyncio.sleep(0.5)
    t_open = time.time()
    await ctl(sim.control, "io", "door open")
    alarm_at = held_at = None
    while client.poll() is None or alarm_at is None or held_at is None:
        peak = max(peak, _rss_mb())
        if alarm_at is None and "DOOR_OPEN" in c.interlocks.active_alarms:
            alarm_at = time.time()
        if held_at is None and c.state == State.HELD:
            held_at = time.time()
        if time.time() - t_open > 30:
            break
        await asyncio.sleep(0.005)
    trips = [t for name, t in c.interlocks.trip_times if name == "door"]
    out["door_trip_after_s"] = trips[0] - t_open if trips else None
    out["door_alarm_seen_after_s"] = None if alarm_at is None else alarm_at - t_open
    out["held_after_s"] = None if held_at is None else held_at - t_open
    out["rss_peak_mb"] = peak
    results = json.loads(client.communicate(timeout=60)[0])
    out["posts"] = len(results)
    out["statuses"] = sorted({r["status_line"] for r in results})
    out["max_answer_s"] = max((r["after_s"] for r in results), default=None)
    out["posts_while_door_open"] = sum(1 for r in results if r["t_start"] > t_open)
    await ctl(sim.control, "io", "door closed")
    await asyncio.sleep(0.1)
    await asyncio.wait_for(c.send(Command.UNHOLD), 10)


def _client(url: str, duration_s: float = 4.0) -> None:
    """Three clients in parallel, each POSTing 200 MB to /login again and again for ``duration_s``: each
    upload sends until it is answered (or 200 MB are out). Prints ``sending`` once all three are under way,
    then one JSON list of the answers."""
    import socket
    import threading

    host, port = url.split("//")[1].rstrip("/").split(":")
    results: list[dict] = []
    started = threading.Barrier(4)

    def upload() -> dict:
        total = 200 * 1024 * 1024
        chunk = b"a" * (1024 * 1024)
        s = socket.create_connection((host, int(port)), timeout=30)
        head = f"POST /login HTTP/1.1\r\nHost: {host}:{port}\r\n"
        head += f"Content-Type: application/x-www-form-urlencoded\r\nContent-Length: {total}\r\n\r\n"
        t0 = time.time()
        s.sendall(head.encode())
        s.setblocking(False)
        sent, reply = 0, b""
        while sent < total and b"\r\n" not in reply:
            try:
                reply += s.recv(4096)
            except BlockingIOError:
                pass
            except OSError:
                break
            try:
                sent += s.send(chunk)
            except BlockingIOError:
                time.sleep(0.001)
            except OSError:
                break
        s.setblocking(True)
        s.settimeout(5)
        while b"\r\n" not in reply:
            try:
                data = s.recv(4096)
            except OSError:
                break
            if not data:
                break
            reply += data
        s.close()
        return {"status_line": reply.split(b"\r\n")[0].decode(), "t_start": t0, "after_s": time.time() - t0}

    def one() -> None:
        results.append(upload())
        started.wait()
        t_end = time.time() + duration_s
        while time.time() < t_end:
            results.append(upload())

    threads = [threading.Thread(target=one) for _ in range(3)]
    for t in threads:
        t.start()
    started.wait()
    print("sending", flush=True)
    for t in threads:
        t.join()
    print(json.dumps(results))


def _summarise_doors(out: dict) -> None:
    """The motions written more than 20 ms after a confirmed opening, and the times to Held."""
    late, reactions = [], []
    writes = out.pop("motion_writes")
    for o in out["openings"]:
        after = [(t - o["t_open"], k) for t, k in writes if o["t_open"] < t < o["t_close"]]
        late += [a for a in after if a[0] > 0.020]
        raced = [t - o["t_sent"] for t, _ in writes if o["t_sent"] <= t <= o["t_open"]]
        if o["state"] == "Held":
            reactions.append(o["t_held"] - o["t_open"])
        o["writes_while_confirming"] = raced
    out["summary"] = {
        "openings": len(out["openings"]),
        "motions_written_over_20ms_after_open": len(late),
        "late": late,
        "max_open_to_held_s": max(reactions, default=None),
        "aborted_meanwhile": [o["state"] for o in out["openings"]].count("Aborted"),
        "motion_writes": len(writes),
    }


def main(argv: list[str]) -> int:
    if argv[0] == "client":
        _client(argv[1])
        return 0
    if argv[0] == "idle":
        print("sending", flush=True)
        time.sleep(4.0)
        print("[]")
        return 0
    mode = argv[0]
    n = int(argv[1]) if mode == "doors" else 0
    cfg_file, outdir = argv[-2:]
    outdir = Path(outdir)
    outdir.mkdir(parents=True, exist_ok=True)
    data = yaml.safe_load(Path(cfg_file).read_text())
    data["simulation"]["twin_socket"] = str(outdir / "twin.sock")
    data["simulation"]["time_scale"] = 0.3  # motions take modelled time: openings fall inside motions
    cfg_path = outdir / "cell.yaml"
    cfg_path.write_text(yaml.safe_dump(data, sort_keys=False))
    cfg, cfg_path = load_config(str(cfg_path))
    recipe = load_recipe("ka-real")
    configure_logging(outdir / "run.jsonl")
    out: dict = {"mode": mode}
    with WireSim(cfg, cfg_path, recipe, log_dir=str(outdir / "logs")) as sim:
        parts = max(12, n + 10) if mode == "doors" else 40
        session = open_session(
            cfg, cfg_path, recipe, db_path=outdir / "cell.db", lot_id=f"HOSTILE-{mode.upper()}", parts=parts
        )
        c = session.controller

        async def run() -> State:
            writes = _record_motion_writes(c.raw_devices.robot)
            listen = Listen(hmi="127.0.0.1:0") if mode != "doors" else Listen()
            async with operator_servers(session, listen) as served:
                task = asyncio.create_task(session.run())
                if mode == "doors":
                    await _doors(sim, c, n, out)
                else:  # posts, or posts-control (the same without the uploads)
                    await _posts(sim, c, served.urls["hmi"], out)
                out["motion_writes"] = writes
                if mode == "doors":
                    _summarise_doors(out)
                    print(json.dumps(out["summary"]), file=sys.stderr)  # kept if the lot then fails
                return await asyncio.wait_for(task, 600)

        out["end_state"] = asyncio.run(run()).label
        out["parts_done"] = c.stats.parts_done
        out["twin"] = sim.twin_status()
    out.pop("motion_writes", None)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
