"""The wire-level simulated cell: the digital twin served on a Unix socket plus one device-simulator process
per device, each speaking the device's real bytes, so that ``cell run --config cells/sim-wire.yaml`` drives
the real adapters (``adapters.anyfeed``, ``adapters.vplus``, ``adapters.gige``, ``adapters.modbus_io``).

Process layout (``cell sim serve``)::

    serve process ── twin (sim_adapters.twin.Twin) on simulation.twin_socket (JSON lines, twin_link)
      ├─ sim_adapters.anyfeed_sim  --tcp feeder_port      --twin SOCK   feeder_action() per completed motion
      ├─ sim_adapters.vplus_sim    --port robot_port      --twin SOCK   robot_at() / robot_gripper()
      │    (or sim_adapters.vplus_vm: cellserver.V2 in the V+ interpreter, simulation.robot_server)
      ├─ sim_adapters.modbus_sim   --port io_port         --twin SOCK   io_inputs() on every input read
      ├─ sim_adapters.gige_sim     --ip feeder_camera_ip  --twin SOCK   render("feeder") per trigger
      └─ sim_adapters.gige_sim     --ip inspection_camera_ip ...        render("inspection") per trigger

:func:`child_specs` is that table as data (``cell sim endpoints`` prints it). Every child is started through
``python -m cell.sim.wire_cell exec MODULE ...``, which asks the kernel to SIGTERM it when its parent dies, so a
killed serve process leaves no simulator behind.

Ports and addresses come from the config's ``simulation`` section and must agree with what the ``devices``
section tells the adapters (:func:`endpoint_mismatches`). One fake GigE camera needs one IP address (GVCP
listens on UDP 3956); 127.0.0.2 exists on ``lo`` only inside a network namespace, which
:func:`reexec_in_private_netns` creates (root only) and :func:`setup_private_loopback` configures from inside.
The host's network configuration is never touched: the set-up refuses to run in a namespace it did not make.

The simulated operator (``simulation.operator``): :func:`served_twin_operator` gives the controller a
``cell.sim.operator.TwinOperator`` over the served twin, as the in-process simulated cell has one over its own.
"""

from __future__ import annotations

import contextlib
import json
import os
import queue
import shutil
import signal
import stat
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import structlog

from cell.errors import ConfigError
from sim_adapters.control_channel import TOKEN_FIELD, send_control

if TYPE_CHECKING:  # the simulator processes start through this module: keep their imports light
    from cell.config import CellConfig

log = structlog.get_logger("cell.wire_sim")

#: width, height (px) of the twin's close-up rig frames (``Twin.render("inspection")``)
INSPECTION_SIZE_PX = (1360, 1024)
#: serial numbers of the fake cameras: their Aravis device ids are ``Aravis-Fake-<serial>``
CAMERA_SERIALS = {"feeder_camera": "FEEDER", "inspection_camera": "INSPECT"}
#: the parent's pid, for a child started through ``exec`` to check it is not already an orphan
PARENT_ENV = "WASHER_CELL_PARENT_PID"
#: the inode of the host's network namespace, set by :func:`reexec_in_private_netns` for the child
NETNS_ENV = "WASHER_CELL_HOST_NETNS"
STOP_TIMEOUT_S = 5.0
#: simulation.robot_server -> the robot's process: the simulator, or cellserver.V2 in the V+ interpreter
ROBOT_SERVERS = {"simulator": "sim_adapters.vplus_sim", "interpreter": "sim_adapters.vplus_vm"}


class WireSimError(RuntimeError):
    """A simulator process did not start, died, or refused a knob."""


# ------------------------------------------------------------------------------------------ the table (data)


@dataclass(frozen=True)
class ChildSpec:
    """One simulator process. ``knobs``: ``"tcp"`` (JSON lines on the control port named by the ready-line
    key ``control_key``) or ``"stdin"`` (text lines on the process's stdin, JSON replies on its stdout)."""

    name: str
    module: str
    args: tuple[str, ...]
    knobs: str
    control_key: str | None = None

    def argv(self) -> list[str]:
        return [sys.executable, "-m", "cell.sim.wire_cell", "exec", self.module, *self.args]


def child_specs(
    cfg: CellConfig,
    *,
    twin_socket: str,
    time_scale: float,
    seed: int,
    io_map_path: str,
    feeder_size_px: tuple[int, int],
    faults: str | None = None,
) -> tuple[ChildSpec, ...]:
    """The simulator processes of a wire-level cell, in start order (the twin must already be served).
    ``faults``: a fault plan file every simulator gets as ``--faults`` (each fires its own rows)."""
    specs = _child_specs(cfg, twin_socket, time_scale, seed, io_map_path, feeder_size_px)
    if faults is None:
        return specs
    return tuple(
        ChildSpec(s.name, s.module, (*s.args, "--faults", faults), s.knobs, s.control_key) for s in specs
    )


def _child_specs(cfg, twin_socket, time_scale, seed, io_map_path, feeder_size_px) -> tuple[ChildSpec, ...]:
    sim = cfg.simulation
    ts = repr(float(time_scale))
    fw, fh = feeder_size_px
    iw, ih = INSPECTION_SIZE_PX
    return (
        ChildSpec(
            "feeder",
            "sim_adapters.anyfeed_sim",
            ("--tcp", str(sim.feeder_port), "--time-scale", ts, "--seed", str(seed), "--twin", twin_socket),
            "tcp",
            "control",
        ),
        ChildSpec(
            "robot",
            ROBOT_SERVERS[sim.robot_server],
            (
                "--port",
                str(sim.robot_port),
                "--time-scale",
                ts,
                "--twin",
                twin_socket,
                # one word: a box starting with a negative number would read as an option
                "--workspace="
                + ",".join(f"{v:g}" for v in (*cfg.workspace.x_mm, *cfg.workspace.y_mm, *cfg.workspace.z_mm)),
            ),
            "tcp",
            "control_port",
        ),
        ChildSpec(
            "io",
            "sim_adapters.modbus_sim",
            ("--port", str(sim.io_port), "--map", io_map_path, "--twin", twin_socket, "--quit-on-eof"),
            "stdin",
        ),
        ChildSpec(
            "feeder_camera",
            "sim_adapters.gige_sim",
            (
                "--ip",
                sim.feeder_camera_ip,
                "--serial",
                CAMERA_SERIALS["feeder_camera"],
                "--width",
                str(fw),
                "--height",
                str(fh),
                "--twin",
                twin_socket,
                "--camera-name",
                "feeder",
                "--quit-on-eof",
            ),
            "stdin",
        ),
        ChildSpec(
            "inspection_camera",
            "sim_adapters.gige_sim",
            (
                "--ip",
                sim.inspection_camera_ip,
                "--serial",
                CAMERA_SERIALS["inspection_camera"],
                "--width",
                str(iw),
                "--height",
                str(ih),
                "--twin",
                twin_socket,
                "--camera-name",
                "inspection",
                "--quit-on-eof",
            ),
            "stdin",
        ),
    )


def endpoint_mismatches(cfg: CellConfig) -> list[tuple[str, str]]:
    """``(field path, message)`` for every device whose adapter would not reach its simulator."""
    d, sim = cfg.devices, cfg.simulation
    out: list[tuple[str, str]] = []
    for name in ("feeder", "robot", "feeder_camera", "inspection_camera", "io"):
        kind = getattr(d, name).kind
        if kind == "sim":
            out.append(
                (
                    f"devices.{name}.kind",
                    "'sim': a wire-level cell needs real adapters "
                    "(cells/sim.yaml runs in-process: cell run --sim)",
                )
            )
    if d.feeder.kind == "anyfeed":
        want = f"socket://127.0.0.1:{sim.feeder_port}"
        if d.feeder.port not in (want, f"socket://localhost:{sim.feeder_port}"):
            out.append(
                (
                    "devices.feeder.port",
                    f"{d.feeder.port!r} is not the simulator's {want!r} (simulation.feeder_port)",
                )
            )
    for name, port_field in (("robot", "robot_port"), ("io", "io_port")):
        dev = getattr(d, name)
        if dev.kind == "sim":
            continue
        want_port = getattr(sim, port_field)
        if dev.host not in ("127.0.0.1", "localhost") or dev.port != want_port:
            out.append(
                (
                    f"devices.{name}",
                    f"{dev.host}:{dev.port} is not the simulator's 127.0.0.1:{want_port} "
                    f"(simulation.{port_field})",
                )
            )
    for name, ip_field in (
        ("feeder_camera", "feeder_camera_ip"),
        ("inspection_camera", "inspection_camera_ip"),
    ):
        dev = getattr(d, name)
        if dev.kind == "sim":
            continue
        ip = getattr(sim, ip_field)
        if dev.id not in (ip, f"Aravis-Fake-{CAMERA_SERIALS[name]}"):
            out.append(
                (
                    f"devices.{name}.id",
                    f"{dev.id!r} is neither the simulator's IP {ip!r} "
                    f"(simulation.{ip_field}) nor Aravis-Fake-{CAMERA_SERIALS[name]}",
                )
            )
    if d.io.kind == "modbus":
        from adapters.modbus_io import IOMap, IOMapError

        try:  # the simulator wires its inputs through the same map: a bad one must fail here, not in a child
            IOMap.from_dict({**d.io.map, "device_id": d.io.device_id}, where="devices.io.map")
        except IOMapError as exc:
            out.append((exc.key, exc.message))
    if sim.feeder_camera_ip == sim.inspection_camera_ip:
        out.append(
            (
                "simulation.inspection_camera_ip",
                f"{sim.inspection_camera_ip}: each fake GigE camera needs its own IP (GVCP is UDP 3956)",
            )
        )
    return out


def check_wire_config(cfg: CellConfig, cfg_path: Path) -> None:
    """Raise ``ConfigError`` naming the first field at which ``cfg`` is not a wire-level simulated cell."""
    bad = endpoint_mismatches(cfg)
    if bad:
        field, message = bad[0]
        raise ConfigError(f"{cfg_path}: {field}", message)


# ------------------------------------------------------------------------------------ network namespace


def interface_addresses() -> set[str] | None:
    """IPv4 addresses assigned to this network namespace's interfaces (None: ``ip`` is not installed).

    Binding a socket is no test: Linux routes all of 127.0.0.0/8 to ``lo``, but Aravis' fake camera looks
    for an interface that carries the address."""
    ip = shutil.which("ip")
    if ip is None:
        return None
    out = subprocess.run([ip, "-o", "-4", "addr", "show"], capture_output=True, text=True, check=False).stdout
    found = set()
    for line in out.splitlines():
        words = line.split()
        if "inet" in words:
            found.add(words[words.index("inet") + 1].split("/")[0])
    return found


def missing_camera_addresses(cfg: CellConfig) -> list[str]:
    """Camera IPs of ``cfg.simulation`` that no interface carries here (127.0.0.1 is always assumed)."""
    have = interface_addresses() or {"127.0.0.1"}
    have.add("127.0.0.1")
    wanted = (cfg.simulation.feeder_camera_ip, cfg.simulation.inspection_camera_ip)
    return [ip for ip in dict.fromkeys(wanted) if ip not in have]


def netns_inode() -> int:
    return os.stat("/proc/self/ns/net").st_ino


def private_netns_problem() -> str | None:
    """Why this process cannot make its own network namespace, or None when it can."""
    if not sys.platform.startswith("linux"):
        return f"network namespaces need Linux (this is {sys.platform})"
    if os.geteuid() != 0:
        return "creating a network namespace (unshare -n) needs root"
    for tool in ("unshare", "ip"):
        if shutil.which(tool) is None:
            return f"'{tool}' is not installed (util-linux / iproute2)"
    probe = subprocess.run(["unshare", "--net", "--", "true"], capture_output=True, text=True, check=False)
    if probe.returncode != 0:
        return f"unshare -n is not permitted here: {probe.stderr.strip() or probe.returncode}"
    return None


def reexec_in_private_netns(argv: list[str]) -> int:
    """Run ``argv`` in a new network namespace of its own (root); returns its exit code. The child finds the
    host namespace's inode in ``NETNS_ENV`` and so knows that its namespace is private."""
    env = {**os.environ, NETNS_ENV: str(netns_inode())}
    proc = subprocess.Popen(["unshare", "--net", "--", *argv], env=env)
    try:
        return proc.wait()
    except KeyboardInterrupt:  # the child got the same SIGINT: give it time to stop its simulators
        try:
            return proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            return proc.wait()


def in_private_netns() -> bool:
    host = os.environ.get(NETNS_ENV)
    return bool(host) and host.isdigit() and int(host) != netns_inode()


def setup_private_loopback(addresses: list[str]) -> None:
    """Bring ``lo`` up and add ``addresses`` (/8) to it, only inside the namespace that
    :func:`reexec_in_private_netns` made: a namespace shared with the host is refused."""
    if not in_private_netns():
        raise WireSimError(
            "refusing to change the network configuration of a namespace this program did not create"
        )
    have = interface_addresses() or set()
    steps = [["ip", "link", "set", "lo", "up"]]
    steps += [["ip", "addr", "add", f"{a}/8", "dev", "lo"] for a in addresses if a not in have]
    for cmd in steps:
        r = subprocess.run(cmd, capture_output=True, text=True, check=False)
        if r.returncode != 0:
            raise WireSimError(f"{' '.join(cmd)}: {r.stderr.strip()}")


def serve_cameras_here(cfg: CellConfig, argv: list[str]) -> int | None:
    """Make the camera IPs of ``cfg`` exist for this command: None when they do here (already, or inside the
    private namespace this command re-executed itself in, whose ``lo`` gets them now); else, as root, the exit
    code of ``argv`` (this same command) re-executed in a private network namespace."""
    from cell.errors import InputError

    if in_private_netns():
        die_with_parent()  # the re-executing parent outside the namespace is the one the user controls
        setup_private_loopback(missing_camera_addresses(cfg))
        return None
    missing = missing_camera_addresses(cfg)
    if not missing:
        return None
    problem = private_netns_problem()
    if problem is not None:
        raise InputError(
            "simulation.inspection_camera_ip", f"{', '.join(missing)} is on no interface and {problem}"
        )
    return reexec_in_private_netns(argv)


# ------------------------------------------------------------------------------------------ child processes


def die_with_parent() -> None:
    """Ask the kernel to SIGTERM this process when its parent exits (Linux ``PR_SET_PDEATHSIG``)."""
    if not sys.platform.startswith("linux"):
        return
    import ctypes

    with contextlib.suppress(OSError, AttributeError):
        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGTERM), 0, 0, 0)


def exec_module(argv: list[str]) -> None:
    """``python -m cell.sim.wire_cell exec MODULE [ARGS...]``: run MODULE as ``__main__``, dying with the parent."""
    import runpy

    if not argv:
        raise SystemExit("usage: python -m cell.sim.wire_cell exec MODULE [ARGS...]")
    die_with_parent()
    parent = os.environ.get(PARENT_ENV, "")
    if parent.isdigit() and os.getppid() != int(parent):
        raise SystemExit(0)  # the parent died before the death signal was armed
    module, *rest = argv
    sys.argv = [module, *rest]
    runpy.run_module(module, run_name="__main__", alter_sys=True)


class Child:
    """A running simulator process: its ready line, its stdout lines after that, its knobs."""

    def __init__(self, spec: ChildSpec, log_path: Path) -> None:
        self.spec = spec
        self.log_path = log_path
        self.ready: dict[str, Any] = {}
        self._lines: queue.Queue[str | None] = queue.Queue()
        self._lock = threading.Lock()
        self._log_file = open(log_path, "ab")  # noqa: SIM115 - lives as long as the child
        self.proc = subprocess.Popen(
            spec.argv(),
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._log_file,
            text=True,
            bufsize=1,
            env={**os.environ, PARENT_ENV: str(os.getpid())},
        )
        threading.Thread(target=self._read, name=f"{spec.name}-stdout", daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self._lines.put(line)
        self._lines.put(None)

    def wait_ready(self, deadline: float) -> dict[str, Any]:
        while True:
            try:
                line = self._lines.get(timeout=max(0.01, deadline - time.monotonic()))
            except queue.Empty:
                raise WireSimError(f"{self.spec.name}: no ready line in time ({self._tail()})") from None
            if line is None:
                raise WireSimError(
                    f"{self.spec.name}: exited with {self.proc.wait()} before it was ready ({self._tail()})"
                )
            with contextlib.suppress(json.JSONDecodeError):
                msg = json.loads(line)
                if isinstance(msg, dict) and msg.get("ready"):
                    self.ready = msg
                    return msg

    def _tail(self) -> str:
        with contextlib.suppress(OSError):
            lines = self.log_path.read_text(errors="replace").strip().splitlines()
            if lines:
                return f"last log line: {lines[-1][-300:]}"
        return f"log: {self.log_path}"

    @property
    def alive(self) -> bool:
        return self.proc.poll() is None

    def control(self, payload: str | dict, timeout_s: float = 5.0) -> dict[str, Any]:
        """Send one knob command; returns the simulator's JSON reply. A TCP control channel gets the token the
        child printed in its ready line (:mod:`sim_adapters.control_channel`)."""
        if not self.alive:
            raise WireSimError(f"{self.spec.name}: not running (exit code {self.proc.returncode})")
        with self._lock:
            if self.spec.knobs == "tcp":
                port = int(self.ready[self.spec.control_key])
                token = str(self.ready.get(TOKEN_FIELD, ""))
                return send_control(port, token, payload, timeout_s=timeout_s)
            else:
                if not isinstance(payload, str):
                    raise WireSimError(f"{self.spec.name}: knobs are text lines (e.g. 'door open'), not JSON")
                assert self.proc.stdin is not None
                self.proc.stdin.write(payload.strip() + "\n")
                self.proc.stdin.flush()
                try:
                    reply = self._lines.get(timeout=timeout_s) or ""
                except queue.Empty:
                    reply = ""
        if not reply:
            raise WireSimError(f"{self.spec.name}: no reply to {payload!r}")
        return json.loads(reply)

    def stop(self) -> int:
        """SIGTERM (every simulator stops cleanly on it), SIGKILL after ``STOP_TIMEOUT_S``; the exit code."""
        if self.proc.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(STOP_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self.proc.stdin, self.proc.stdout):
            with contextlib.suppress(OSError):
                if stream is not None:
                    stream.close()
        self._log_file.close()
        return self.proc.returncode


# --------------------------------------------------------------------------------------------- the cell


def _write_atomic(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    with os.fdopen(fd, "w", encoding="utf-8") as fh:
        fh.write(text)
    os.replace(tmp, path)


class WireSim:
    """The twin and its simulator processes. ``start()`` returns the endpoints once every simulator printed
    its ready line; ``stop()`` stops them all, removes the twin socket and returns the final status (twin
    counts, children's exit codes). Use as a context manager.

    ``time_scale``: device time factor of every simulator (1 real time, 0 as fast as the wire goes);
    ``seed``/``hopper_parts`` override the config's twin settings; ``log_dir`` receives one stderr log per
    simulator.
    """

    def __init__(
        self,
        cfg: CellConfig,
        cfg_path: Path,
        recipe,
        *,
        seed: int | None = None,
        hopper_parts: int | None = None,
        time_scale: float | None = None,
        log_dir: str | Path | None = None,
        ready_timeout_s: float = 90.0,
        faults: str | Path | None = None,
    ) -> None:
        check_wire_config(cfg, cfg_path)
        #: a fault plan file (already checked: ``sim_adapters.wire_faults.load_wire_plan``) for every simulator
        self.faults = str(Path(faults).resolve()) if faults is not None else None
        self.cfg, self.cfg_path, self.recipe = cfg, cfg_path, recipe
        self.seed = cfg.simulation.seed if seed is None else seed
        self.hopper_parts = hopper_parts
        self.time_scale = cfg.simulation.time_scale if time_scale is None else time_scale
        self.log_dir = Path(log_dir or "out/logs/sim-wire")
        self.ready_timeout_s = ready_timeout_s
        self.twin_socket = cfg.simulation.twin_socket
        self.twin = None
        self.children: dict[str, Child] = {}
        self.endpoints: dict[str, Any] = {}
        self._server = None
        self._tmp: tempfile.TemporaryDirectory | None = None
        self._log = log.bind(config=str(cfg_path))

    # -- lifecycle -----------------------------------------------------------------------------------

    def start(self) -> dict[str, Any]:
        from cell import assemble
        from cell.plan import plan_for_cell
        from sim_adapters.twin import Twin, serve_twin
        from sim_adapters.twin_link import TwinLinkError, refuse_existing

        missing = missing_camera_addresses(self.cfg)
        if missing:
            field = (
                "feeder_camera_ip"
                if self.cfg.simulation.feeder_camera_ip in missing
                else "inspection_camera_ip"
            )
            raise ConfigError(
                f"{self.cfg_path}: simulation.{field}",
                f"{', '.join(missing)} is on no interface here; a fake GigE camera needs its own address "
                f"(run 'cell sim lot' as root, which makes a private network namespace, or see "
                f"sim_adapters/gige_sim.py)",
            )
        try:
            refuse_existing(self.twin_socket)  # never replace or remove what this run did not create
        except TwinLinkError as exc:
            raise ConfigError(f"{self.cfg_path}: simulation.twin_socket", str(exc)) from None
        calibration = assemble.load_calibration(self.cfg, self.cfg_path)
        self.twin = Twin(
            assemble.twin_config(
                self.cfg,
                plan_for_cell(self.recipe, self.cfg, calibration),
                calibration,
                seed=self.seed,
                hopper_parts=self.hopper_parts,
                time_scale=self.time_scale,
            )
        )
        try:
            self._server = serve_twin(self.twin, self.twin_socket)
        except TwinLinkError as exc:
            raise ConfigError(f"{self.cfg_path}: simulation.twin_socket", str(exc)) from None
        self._tmp = tempfile.TemporaryDirectory(prefix="wire-sim-")
        io_map_path = Path(self._tmp.name) / "io-map.yaml"
        io = self.cfg.devices.io
        io_map_path.write_text(json.dumps({**io.map, "device_id": io.device_id}))  # JSON is YAML
        specs = child_specs(
            self.cfg,
            twin_socket=self.twin_socket,
            time_scale=self.time_scale,
            seed=self.seed,
            io_map_path=str(io_map_path),
            feeder_size_px=tuple(calibration.image_size),
            faults=self.faults,
        )
        self.log_dir.mkdir(parents=True, exist_ok=True)
        try:
            for spec in specs:  # all start at once; the slow imports overlap
                self.children[spec.name] = Child(spec, self.log_dir / f"{spec.name}.log")
            deadline = time.monotonic() + self.ready_timeout_s
            for child in self.children.values():
                child.wait_ready(deadline)
        except BaseException:
            self.stop()
            raise
        self.endpoints = self._endpoints()
        self._log.info("wire_sim.ready", **{k: v for k, v in self.endpoints.items() if k != "ready"})
        return self.endpoints

    def _endpoints(self) -> dict[str, Any]:
        sim, c = self.cfg.simulation, self.children
        return {
            "ready": True,
            "config": str(self.cfg_path),
            "recipe": self.recipe.name,
            "seed": self.seed,
            "time_scale": self.time_scale,
            "twin_socket": self.twin_socket,
            "serve_pid": os.getpid(),
            "feeder": {
                "url": f"socket://127.0.0.1:{sim.feeder_port}",
                "control_port": c["feeder"].ready.get("control"),
            },
            "robot": {
                "host": "127.0.0.1",
                "port": sim.robot_port,
                "control_port": c["robot"].ready.get("control_port"),
            },
            "io": {"host": "127.0.0.1", "port": sim.io_port},
            "feeder_camera": {
                "ip": sim.feeder_camera_ip,
                "device_id": c["feeder_camera"].ready.get("device_id"),
            },
            "inspection_camera": {
                "ip": sim.inspection_camera_ip,
                "device_id": c["inspection_camera"].ready.get("device_id"),
            },
            "pids": {name: ch.proc.pid for name, ch in c.items()},
            "faults": self.faults,
            "logs": str(self.log_dir),
        }

    def twin_status(self) -> dict[str, Any]:
        """Where every washer is (``Twin.conservation()``), the pallets the operator exchanged and how many
        defective washers ended on a pallet or in the reject bin."""
        if self.twin is None:
            return {}
        parts = list(self.twin.parts)
        return {
            **self.twin.conservation(),
            "pallets_done": self.twin.pallets_done,
            "pallet_number": self.twin.pallet_number,
            "pallet_slots": sorted(list(k) for k in self.twin.pallet_contents()),
            # hidden truth the cell cannot see: defective washers that reached a pallet
            "defective_on_pallet": sum(1 for q in parts if q.location == "pallet" and q.defects),
            "defective_in_reject_bin": sum(1 for q in parts if q.location == "reject_bin" and q.defects),
        }

    def control(self, device: str, payload: str | dict) -> dict[str, Any]:
        if device not in self.children:
            raise WireSimError(f"unknown device {device!r} (known: {', '.join(self.children)})")
        return self.children[device].control(payload)

    def dead_children(self) -> dict[str, int]:
        return {n: ch.proc.returncode for n, ch in self.children.items() if not ch.alive}

    def stop(self) -> dict[str, Any]:
        started = bool(self.children) or self._server is not None
        children = {}
        for name, child in reversed(list(self.children.items())):
            children[name] = {"pid": child.proc.pid, "exit_code": child.stop()}
        if self._server is not None:
            from sim_adapters.twin_link import stop_twin

            stop_twin(self._server, self.twin_socket)
            self._server = None
        if self._tmp is not None:
            self._tmp.cleanup()
            self._tmp = None
        status = {
            "stopped": True,
            "twin": self.twin_status(),
            "children": children,
            "twin_socket_removed": not os.path.exists(self.twin_socket),
        }
        if started:
            self._log.info("wire_sim.stopped", twin=status["twin"], children=children)
        return status

    def __enter__(self) -> WireSim:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# ------------------------------------------------------------------------------ serve: the console loop


def serve_forever(
    sim: WireSim, *, out=None, status_out: Path | None = None, stop: threading.Event | None = None
) -> dict[str, Any]:
    """Print the endpoints, answer console lines on stdin until SIGINT/SIGTERM or ``quit``, stop everything
    and print (and with ``status_out`` write) the final status. Returns that status.

    Console lines, each answered with one JSON line: ``status``; ``twin``; ``DEVICE PAYLOAD`` (the device's
    knob: JSON for ``feeder``/``robot``, text for ``io``/``feeder_camera``/``inspection_camera``); ``quit``.
    """
    out = out or sys.stdout
    stop = stop or threading.Event()
    write_lock = threading.Lock()

    def emit(obj: dict[str, Any]) -> None:
        with write_lock:
            out.write(json.dumps(obj) + "\n")
            out.flush()

    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        sim.start()
        emit(sim.endpoints)
        threading.Thread(target=_console, args=(sim, emit, stop), name="console", daemon=True).start()
        reported: set[str] = set()
        while not stop.wait(0.2):
            for name, code in sim.dead_children().items():
                if name not in reported:  # a test may kill a simulator on purpose: report, keep serving
                    reported.add(name)
                    log.warning("wire_sim.child_exited", device=name, exit_code=code)
    finally:
        status = sim.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if status_out is not None:
        _write_atomic(status_out, json.dumps(status, indent=2) + "\n")
    emit(status)
    return status


def _console(sim: WireSim, emit: Callable[[dict], None], stop: threading.Event) -> None:
    for line in sys.stdin:
        if stop.is_set():
            return
        words = line.strip().split(None, 1)
        if not words:
            continue
        try:
            if words[0] == "quit":
                stop.set()
                return
            if words[0] == "status":
                emit({"ok": True, "twin": sim.twin_status(), "dead": sim.dead_children(), **sim.endpoints})
            elif words[0] == "twin":
                emit({"ok": True, **sim.twin_status()})
            elif len(words) == 2:
                payload: str | dict = words[1]
                if sim.children.get(words[0]) and sim.children[words[0]].spec.knobs == "tcp":
                    payload = json.loads(words[1])
                emit({"device": words[0], **sim.control(words[0], payload)})
            else:
                raise WireSimError(
                    f"unknown console line {line.strip()!r} (status | twin | quit | DEVICE PAYLOAD)"
                )
        except (WireSimError, ValueError, OSError) as exc:
            emit({"ok": False, "error": str(exc)})


# ------------------------------------------------------------------------------------ the pallet operator


def served_time_scale(cfg: CellConfig) -> float | None:
    """The time factor of the simulators a wire-level cell talks to, as its served twin gives it; None when no
    twin is served at ``simulation.twin_socket`` (a real cell: its own waits run in real time)."""
    from sim_adapters.twin_link import TwinLinkError, connect_twin

    if cfg.all_simulated or not _is_socket(cfg.simulation.twin_socket):
        return None
    try:
        twin = connect_twin(cfg.simulation.twin_socket)
    except (OSError, EOFError, TwinLinkError):
        return None
    try:
        return twin.time_scale()
    except (OSError, EOFError, TwinLinkError, ValueError):
        return None
    finally:
        twin.close()


def _is_socket(path: str) -> bool:
    try:
        return stat.S_ISSOCK(os.stat(path).st_mode)
    except OSError:
        return False


def served_twin_operator(cfg: CellConfig):
    """The simulated operator for a wire-level simulated cell: when ``simulation.operator`` is set, the devices
    are real adapters and a twin is being served at ``simulation.twin_socket``; else None (a real cell's operator
    acts by hand)."""
    from cell.sim.operator import TwinOperator
    from sim_adapters.twin_link import connect_twin

    sim = cfg.simulation
    if not sim.operator or cfg.all_simulated or not _is_socket(sim.twin_socket):
        return None
    proxy: list = []

    def twin():
        if not proxy:
            proxy.append(connect_twin(sim.twin_socket))
        return proxy[0]

    return TwinOperator(twin, refill_parts=sim.refill_parts)


def describe(cfg: CellConfig, cfg_path: Path, *, time_scale: float | None = None) -> dict[str, Any]:
    """What ``cell sim serve`` would start for ``cfg`` (nothing is started): the table of processes."""
    ts = cfg.simulation.time_scale if time_scale is None else time_scale
    specs = child_specs(
        cfg,
        twin_socket=cfg.simulation.twin_socket,
        time_scale=ts,
        seed=cfg.simulation.seed,
        io_map_path="<io-map.yaml>",
        feeder_size_px=tuple(cfg.calibration.synthetic.image_size)
        if cfg.calibration.synthetic
        else (1024, 768),
    )
    return {
        "config": str(cfg_path),
        "twin_socket": cfg.simulation.twin_socket,
        "problems": [{"field": f, "message": m} for f, m in endpoint_mismatches(cfg)],
        "missing_addresses": missing_camera_addresses(cfg),
        "children": [{**asdict(s), "argv": s.argv()[3:]} for s in specs],
    }


if __name__ == "__main__":
    if len(sys.argv) >= 2 and sys.argv[1] == "exec":
        exec_module(sys.argv[2:])
    else:
        raise SystemExit("usage: python -m cell.sim.wire_cell exec MODULE [ARGS...]")
