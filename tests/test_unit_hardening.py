"""deploy/washer-cell@.service's confinement, judged by systemd and held against what the cell really does.

systemd-analyze scores the unit's exposure (at or below :data:`MAX_EXPOSURE`). Then the cell is traced with
strace: `cell serve` on the simulated cell with its HMI, OPC UA and Modbus TCP servers (and its Sparkplug B
client where mosquitto is), running an order to its end and stopped by SIGTERM; the device side of the adapters (the Anyfeed's serial line on a pty, a V+ style TCP
line client, GigE discovery through Aravis); the trace on a PostgreSQL server. Every system call they make must be one the unit's SystemCallFilter= lines allow, as
systemd expands its groups (`systemd-analyze syscall-filter`), and every socket family one of
RestrictAddressFamilies=: a call or family the unit forbids fails here, not at the plant. The served cell's
writes must land where ProtectSystem=strict lets them (its working directory, the paths its command line names).
"""

from __future__ import annotations

import contextlib
import os
import re
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "deploy" / "washer-cell@.service"
#: The highest overall exposure `systemd-analyze security` may give the unit (0 best, 10 worst; "OK" below 4).
#: systemd 252 scores it 1.8. What remains (the unit's comments say why each stays): the network it serves and
#: its four families, its one capability, the serial ports and dialout, libffi's W+X pages, mbind, the host's
#: users and /proc files, a group-readable umask and no IP address list of the plant's.
MAX_EXPOSURE = 2.0

needs_analyze = pytest.mark.skipif(
    shutil.which("systemd-analyze") is None, reason="needs systemd-analyze (systemd)"
)


def _strace_problem() -> str | None:
    if shutil.which("strace") is None:
        return "needs strace (not installed)"
    r = subprocess.run(["strace", "-f", "-qq", "-o", os.devnull, "true"], capture_output=True, text=True)
    return None if r.returncode == 0 else f"needs strace (ptrace not permitted here: {r.stderr.strip()})"


def service_directives(text: str) -> list[tuple[str, str]]:
    """The [Service] section's ``Key=value`` lines in order (comments and other sections left out)."""
    out, section = [], None
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            key, _, value = line.partition("=")
            out.append((key.strip(), value.strip()))
    return out


def syscall_groups() -> dict[str, list[str]]:
    """Every ``@group`` of `systemd-analyze syscall-filter` with its members (names and nested groups)."""
    r = subprocess.run(["systemd-analyze", "syscall-filter"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 0, r.stderr
    groups: dict[str, list[str]] = {}
    current = None
    for line in r.stdout.splitlines():
        if line.startswith("@"):
            current = groups.setdefault(line.strip(), [])
        elif line.startswith("    ") and current is not None and not line.strip().startswith("#"):
            current.append(line.strip())
        elif not line.strip():
            current = None
    assert "@system-service" in groups and "@default" in groups, r.stdout[:500]
    return groups


def _expand(item: str, groups: dict[str, list[str]]) -> set[str]:
    if not item.startswith("@"):
        return {item.partition(":")[0]}  # a name may carry ":ERRNO"
    assert item in groups, f"{item} is not a group systemd-analyze knows"
    return set().union(*(_expand(x, groups) for x in groups[item]))


def allowed_syscalls(directives: list[tuple[str, str]], groups: dict[str, list[str]]) -> set[str]:
    """What the SystemCallFilter= lines let through, the way systemd merges them (systemd.exec(5)): the first
    line decides allow or deny list; an allow list starts from @default; later lines add, ``~`` lines remove."""
    allowed: set[str] | None = None
    for key, value in directives:
        if key != "SystemCallFilter":
            continue
        if not value:
            allowed = None  # an empty assignment resets the filter
            continue
        deny = value.startswith("~")
        names = set().union(*(_expand(x, groups) for x in value.removeprefix("~").split()))
        if allowed is None:
            assert not deny, "the unit's first SystemCallFilter= is to be an allow list"
            allowed = _expand("@default", groups) | names
        elif deny:
            allowed -= names
        else:
            allowed |= names
    assert allowed is not None, "the unit has no SystemCallFilter="
    return allowed


def allowed_families(directives: list[tuple[str, str]]) -> set[str]:
    values = [v for k, v in directives if k == "RestrictAddressFamilies"]
    assert values and not any(v.startswith("~") for v in values), values
    return set(" ".join(values).split())


class Trace:
    """What an `strace -f -o FILE` run made: each system call by name with how often, and each socket()'s
    address family."""

    CALL = re.compile(r"^\d+\s+([a-z_0-9]+)\(")
    #: the calls that change a file system at the paths they name (openat and open only when opened to write)
    WRITES = frozenset(
        ("mkdir", "mkdirat", "unlink", "unlinkat", "rename", "renameat", "renameat2", "rmdir", "link")
        + ("linkat", "symlink", "symlinkat", "chmod", "fchmodat", "truncate", "mknod", "mknodat", "creat")
    )

    def __init__(self, path: Path) -> None:
        self.calls: dict[str, int] = {}
        self.families: set[str] = set()
        self.fchowns: list[str] = []
        self.written: set[str] = set()  # every path a call wrote, or tried to write, as the call named it
        for line in path.read_text(errors="replace").splitlines():
            m = self.CALL.match(line)
            if m is None:
                continue  # signals, exits, "<... resumed>" halves of calls already counted
            name = m.group(1)
            self.calls[name] = self.calls.get(name, 0) + 1
            if name == "socket":  # socketpair() is not filtered by RestrictAddressFamilies= (systemd.exec(5))
                self.families.add(line[m.end() :].split(",")[0])
            if name == "fchown":
                self.fchowns.append(line)
            opened_to_write = name in ("open", "openat") and re.search(r"O_(WRONLY|RDWR|CREAT|TRUNC)", line)
            if name in self.WRITES or opened_to_write:
                self.written.update(re.findall(r'"([^"]*)"', line[m.end() :]))

    def made_as_the_service_user(self) -> set[str]:
        """The calls, less those only a root process makes: SQLite hands the owner of a database to its
        journal and WAL files with fchown(fd, uid, gid) only when geteuid() is 0 (robustFchown in sqlite3.c),
        so a test run as root traces fchown(N, 0, 0) that the washer-cell user never makes."""
        names = set(self.calls)
        if (
            os.geteuid() == 0
            and self.fchowns
            and all(re.search(r"fchown\(\d+, 0, 0\b", x) for x in self.fchowns)
        ):
            names.discard("fchown")
        return names


def _strace(args: list[str], out: Path, **popen) -> subprocess.Popen:
    # -s 0: no string contents, so the trace stays small (paths and socket families are still printed)
    return subprocess.Popen(["strace", "-f", "-qq", "-s", "0", "-o", str(out), *args], cwd=REPO, **popen)


def _traced_pid(out: Path) -> int:
    """The traced command's pid: that of the trace's first line (its execve)."""
    return int(out.read_text().split(None, 1)[0])


def _stop_traced(proc: subprocess.Popen, out: Path) -> None:
    """A failed test's clean-up: a killed strace leaves its tracee running, so the traced process goes first."""
    if proc.poll() is None:
        with contextlib.suppress(ValueError, IndexError, OSError):
            os.kill(_traced_pid(out), signal.SIGKILL)
        proc.kill()
        proc.wait(10)


def _run_traced(args: list[str], out: Path) -> tuple[subprocess.Popen, str, str]:
    """Run ``args`` to its end under strace (trace in ``out``): the process, its stdout and its stderr."""
    proc = _strace(args, out, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        _stop_traced(proc, out)
    return proc, stdout, stderr


def _check(trace: Trace, what: str) -> None:
    directives = service_directives(UNIT.read_text())
    allowed = allowed_syscalls(directives, syscall_groups())
    made = trace.made_as_the_service_user()
    assert len(made) > 30, f"{what}: only {sorted(made)} traced: strace saw too little to judge"
    assert made <= allowed, (
        f"{what} makes system calls the unit's SystemCallFilter= forbids: {sorted(made - allowed)}"
    )
    families = allowed_families(directives)
    assert trace.families <= families, (
        f"{what} opens sockets of families RestrictAddressFamilies= forbids: {sorted(trace.families - families)}"
    )
    print(
        f"{what}: {len(made)} distinct system calls ({sum(trace.calls.values())} in all), families "
        f"{sorted(trace.families)}: all allowed by the unit"
    )


# -- systemd's own judgement of the unit --------------------------------------------------------------------


def _instance(tmp_path: Path) -> Path:
    """The unit as the instance washer-cell@lab (the README's), as shipped."""
    here = tmp_path / "washer-cell@lab.service"
    here.write_text(UNIT.read_text())
    return here


@needs_analyze
def test_the_unit_scores_at_or_below_the_exposure_ceiling(tmp_path):
    r = subprocess.run(
        ["systemd-analyze", "security", "--offline=yes", "--no-pager", str(_instance(tmp_path))],
        capture_output=True,
        text=True,
        timeout=60,
    )
    m = re.search(r"Overall exposure level for \S+: (\d+\.\d) (\w+)", r.stdout)
    assert m, r.stdout[-2000:] + r.stderr
    exposure, level = float(m.group(1)), m.group(2)
    print(f"systemd-analyze security: {exposure} {level}")
    assert exposure <= MAX_EXPOSURE, f"exposure {exposure} {level} is above {MAX_EXPOSURE}:\n{r.stdout}"


@needs_analyze
def test_the_filter_keeps_the_privileged_calls_out_and_the_families_few():
    """What the filter lines amount to: no call that changes identity, mounts, modules, the clock or the
    scheduler's priorities; the four families; one capability."""
    directives = service_directives(UNIT.read_text())
    allowed = allowed_syscalls(directives, syscall_groups())
    forbidden = "setuid setgroups capset chown mount init_module settimeofday ptrace reboot"
    forbidden += " setpriority sched_setscheduler"
    assert not set(forbidden.split()) & allowed, sorted(set(forbidden.split()) & allowed)
    # clone too: under RestrictNamespaces= systemd answers clone3 with ENOSYS and glibc starts threads with clone
    needed = "read openat socket accept4 epoll_wait futex mbind flock ioctl clone clone3"
    assert set(needed.split()) <= allowed, sorted(set(needed.split()) - allowed)
    assert allowed_families(directives) == {"AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK"}
    caps = dict(directives)
    assert caps["CapabilityBoundingSet"] == caps["AmbientCapabilities"] == "CAP_NET_BIND_SERVICE"


# -- the cell traced ----------------------------------------------------------------------------------------


def _order_state(db: Path) -> str | None:
    try:
        with sqlite3.connect(f"file:{db}?mode=ro", uri=True, timeout=2.0) as conn:
            row = conn.execute("SELECT state FROM orders WHERE lot_id='L1'").fetchone()
    except sqlite3.Error:
        return None
    return row[0] if row else None


def _host_port(url: str) -> tuple[str, int]:
    parts = urlsplit(url)  # opc.tcp://HOST:PORT/..., modbus-tcp://HOST:PORT
    return parts.hostname, parts.port


@needs_analyze
@pytest.mark.slow  # a served cell under strace: ~15-30 s on a shared machine
def test_a_served_cell_makes_only_calls_and_sockets_the_unit_allows(tmp_path):
    problem = _strace_problem()
    if problem:
        pytest.skip(problem)
    db, out = tmp_path / "cell.db", tmp_path / "serve.strace"
    serve = [sys.executable, "-m", "cell", "serve", "--config", "sim", "--db", str(db), "--time-scale", "0"]
    servers = ["--hmi", "127.0.0.1:0", "--opcua", "127.0.0.1:0", "--packtags-modbus", "127.0.0.1:0"]
    broker = None
    if shutil.which("mosquitto") is not None:  # the Sparkplug B telemetry too, to a broker of the test's own
        from test_sparkplug import Broker

        broker = Broker(tmp_path)
        broker.start()
        servers += ["--mqtt", f"127.0.0.1:{broker.port}"]
    proc = _strace(
        [*serve, *servers, "--log", str(tmp_path / "serve.jsonl")],
        out,
        stdin=subprocess.PIPE,
        stderr=subprocess.PIPE,
        stdout=subprocess.DEVNULL,
        text=True,
    )
    try:
        urls: dict[str, str] = {}
        for line in proc.stderr:
            m = re.match(r"serving (hmi|opcua|packtags_modbus): (\S+)", line)
            if m:
                urls[m.group(1)] = m.group(2)
            if len(urls) == 3:
                break
        assert len(urls) == 3, f"cell serve did not serve all three servers (exit {proc.poll()}): {urls}"
        threading.Thread(target=proc.stderr.read, daemon=True).start()  # a full pipe must not stall it
        env = {**os.environ, "CELL_PASSWORD": "operator"}
        lot = [
            "lot",
            "start",
            "--url",
            urls["hmi"],
            "--user",
            "operator",
            "--lot",
            "L1",
            "--recipe",
            "ka-real",
        ]
        r = subprocess.run(
            [sys.executable, "-m", "cell", *lot, "--quantity", "3"],
            cwd=REPO,
            env=env,
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 0, r.stderr
        proc.stdin.write("reset\n")
        proc.stdin.flush()
        # the other two servers answer a client too: OPC UA accepts a connection, Modbus TCP a read of
        # holding register 0 (PackTags' state) from unit 1
        with socket.create_connection(_host_port(urls["opcua"]), timeout=30) as s:
            assert s.getpeername()[1] == _host_port(urls["opcua"])[1]  # accepted by the OPC UA server's port
        with socket.create_connection(_host_port(urls["packtags_modbus"]), timeout=30) as s:
            s.sendall(bytes([0, 1, 0, 0, 0, 6, 1, 3, 0, 0, 0, 1]))
            reply = b""
            while len(reply) < 9 and (chunk := s.recv(64)):
                reply += chunk
            assert reply[7:8] == b"\x03", reply  # a read holding registers reply, not an exception
        t_end = time.monotonic() + 180
        while _order_state(db) != "complete" and time.monotonic() < t_end:
            time.sleep(0.2)
        assert _order_state(db) == "complete", "the traced cell did not finish its 3-part order"
        # stopped as systemd stops it: SIGTERM to the cell (strace's child, the pid of the trace's first line),
        # the Stop path, exit 143 (which strace passes on)
        os.kill(_traced_pid(out), signal.SIGTERM)
        assert proc.wait(60) == 128 + signal.SIGTERM
    finally:
        _stop_traced(proc, out)
        if broker is not None:
            broker.stop()
    if broker is not None:
        assert "New client connected" in broker.log.read_text(), broker.log.read_text()[-1000:]
    what = "HMI + OPC UA + Modbus TCP" + (" + MQTT" if broker is not None else " (no mosquitto: no MQTT)")
    trace = Trace(out)
    _check(trace, f"cell serve (sim, 3-part order, {what}, SIGTERM)")
    # ProtectSystem=strict: the cell writes where the unit lets it, nowhere else. A relative path lands in the
    # working directory (WorkingDirectory=/var/lib/washer-cell); tmp_path stands for the --db and --log paths
    # the unit names there; /tmp is the service's own (PrivateTmp=); /dev holds /dev/null and the serial
    # ports. The program's own tree (this checkout, /opt/washer-cell at the plant) is read-only: Python's
    # bytecode cache alone may try it, and carries on where it cannot write.
    outside = sorted(
        p
        for p in trace.written
        if p.startswith("/")
        and not p.startswith((str(tmp_path), "/tmp/", "/var/tmp/", "/dev/"))
        and "/__pycache__/" not in p
    )
    assert trace.written and not outside, f"the served cell writes where the unit forbids it: {outside}"
    assert any(not p.startswith("/") for p in trace.written), "nothing written in the working directory?"


#: The device side of the adapters, run under strace by the test below: argv = pty path, TCP port.
DEVICES_SCRIPT = """
import asyncio, sys
from adapters.transport import SerialLineTransport, TcpLineTransport

async def main():
    serial = SerialLineTransport(sys.argv[1], name="feeder")
    await serial.open()
    await serial.write_line("F")
    await serial.close()
    robot = TcpLineTransport("127.0.0.1", int(sys.argv[2]), name="robot")
    await robot.open()
    await robot.write_line("here")
    print(await robot.read_line(10.0))
    await robot.close()

asyncio.run(main())
try:
    from adapters.gige import list_cameras
except ImportError:
    sys.exit(0)
try:
    list_cameras()
    print("gige discovery")
except Exception as exc:  # Aravis missing: the serial and TCP paths are still traced
    print(f"no gige: {exc}")
"""


@needs_analyze
@pytest.mark.slow  # three adapters under strace: 2-3 s
def test_the_adapters_device_side_makes_only_calls_and_sockets_the_unit_allows(tmp_path):
    """The Anyfeed's serial port (pyserial, exclusive: flock and termios ioctls) on a pty, a TCP line client as
    the V+ robot's, and GigE discovery (Aravis: netlink for the interfaces, UDP broadcast) where Aravis is."""
    problem = _strace_problem()
    if problem:
        pytest.skip(problem)
    master, slave = os.openpty()
    listener = socket.create_server(("127.0.0.1", 0))

    def robot() -> None:
        conn, _ = listener.accept()
        with conn:
            conn.makefile("rb").readline()
            conn.sendall(b"0,here\r\n")

    threading.Thread(target=robot, daemon=True).start()
    out = tmp_path / "devices.strace"
    try:
        proc, stdout, stderr = _run_traced(
            [sys.executable, "-c", DEVICES_SCRIPT, os.ttyname(slave), str(listener.getsockname()[1])], out
        )
    finally:
        os.close(master)
        os.close(slave)
        listener.close()
    assert proc.returncode == 0 and "0,here" in stdout, stderr[-2000:]
    trace = Trace(out)
    if "gige discovery" in stdout:
        assert {"AF_NETLINK", "AF_INET"} <= trace.families, trace.families  # Aravis' interface list, GVCP
    _check(trace, f"adapters' device side ({stdout.splitlines()[-1]})")


@needs_analyze
def test_the_check_catches_a_call_and_a_family_the_unit_forbids(tmp_path):
    """The same check on a process that lowers its priority (setpriority, of @resources) and opens a packet
    socket (AF_PACKET, refused to an unprivileged user anyway): both named."""
    problem = _strace_problem()
    if problem:
        pytest.skip(problem)
    script = (
        "import os, socket\n"
        "os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0))\n"
        "try:\n    socket.socket(socket.AF_PACKET, socket.SOCK_DGRAM).close()\nexcept OSError:\n    pass\n"
    )
    out = tmp_path / "bad.strace"
    assert _strace([sys.executable, "-c", script], out).wait(60) == 0
    trace = Trace(out)
    with pytest.raises(AssertionError, match=r"SystemCallFilter= forbids: \['setpriority'\]"):
        _check(trace, "a priority change")
    trace.calls.pop("setpriority")
    with pytest.raises(AssertionError, match=r"RestrictAddressFamilies= forbids: \['AF_PACKET'\]"):
        _check(trace, "a packet socket")


#: The trace on a plant's PostgreSQL server, run under strace by the test below: argv = the database URL.
POSTGRES_SCRIPT = """
import sys
from cell.trace import TraceDB

with TraceDB(sys.argv[1], cell_id="harden") as db:
    print("lots", len(list(db.lots())))
"""


@needs_analyze
@pytest.mark.slow  # the schema made under strace: ~3-4 s, with the throwaway server's start on first use
def test_the_trace_on_postgresql_makes_only_calls_and_sockets_the_unit_allows(tmp_path, pg_url):
    """The trace DB on a PostgreSQL server (psycopg and libpq: the schema made, a query answered)."""
    problem = _strace_problem()
    if problem:
        pytest.skip(problem)
    out = tmp_path / "postgres.strace"
    proc, stdout, stderr = _run_traced([sys.executable, "-c", POSTGRES_SCRIPT, pg_url], out)
    assert proc.returncode == 0 and "lots 0" in stdout, stderr[-2000:]
    _check(Trace(out), "the trace on PostgreSQL")
