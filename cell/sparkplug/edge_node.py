"""The cell as a Sparkplug B edge node on the plant's MQTT broker (paho-mqtt), fed from the PackTags hub.

The runner's loop only appends to a bounded store-and-forward buffer (never waits on the broker): the hub's
snapshot changes, every PackML state change (a machine listener, so no state is coalesced away) and every
finished part (``CellController.part_listeners``). A thread of its own owns the MQTT connection:

- each connection is a new client whose MQTT will is the NDEATH with this session's ``bdSeq`` (QoS 1), and
  whose first messages are the NBIRTH (``seq`` 0, ``bdSeq``, ``Node Control/Rebirth``) and the DBIRTH with
  every metric's current value, name, alias and datatype (cell.sparkplug.metrics);
- then the buffer drains as NDATA/DDATA, aliases only, each message the next ``seq`` (0-255, wrapping);
  records older than the birth go out flagged ``is_historical`` with their own timestamps;
- data is published with QoS 0 as Sparkplug requires; after each batch a SUBSCRIBE (QoS 1) to the node's own
  NCMD topic is a barrier: its SUBACK says the broker has taken every message sent before it on this
  connection (MQTT keeps one connection's packets in order), and only then do they leave the buffer. What the
  broker did not confirm before a connection was lost goes out again after the next birth;
- ``Node Control/Rebirth`` in an NCMD (always accepted) publishes the births again; DCMD ``Command/*`` are
  performed only when ``mqtt.commands_enabled``, through the runner's queue (the hub) with the source logged;
- while the broker has been away, or a message has waited, ``behind_alarm_s`` the warning ``MQTT_BEHIND`` is
  open (the cell runs on);
- a stop flushes what is buffered (a few seconds at most), publishes the NDEATH and disconnects.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path

import structlog

from cell.core.packml import Command, State, UnitMode
from cell.errors import ConfigError
from cell.ports.hub import Hub, cancel_tasks
from cell.ports.snapshot import PackTags
from cell.sparkplug import metrics as mt
from cell.sparkplug.payload import SEQ_MODULUS, BadCommand, Sample, Sequence, Topics, decode_command, encode

log = structlog.get_logger("cell.mqtt")
BEHIND_ALARM = "MQTT_BEHIND"
_REFRESH_S = 1.0  # the follower looks at the hub (and the behind alarm) at least this often
_LOOP_S = 0.05  # the MQTT thread's network wait between buffer drains
_WINDOW = 200  # messages sent and not yet confirmed by a barrier, at most
_RECONNECT_S = (0.5, 5.0)  # first and longest wait between connection attempts


def _ms(t_s: float) -> int:
    return int(round(t_s * 1000))


def _password(section) -> str | None:
    if section.password_env is None:
        return None
    value = os.environ.get(section.password_env)
    if not value:
        raise ConfigError("mqtt.password_env", f"{section.password_env} is not set in the environment")
    return value


def _check_tls_files(section) -> None:
    tls = section.tls
    if tls is None:
        return
    for name in ("ca_file", "cert_file", "key_file"):
        path = getattr(tls, name)
        if path is not None and not Path(path).is_file():
            raise ConfigError(f"mqtt.tls.{name}", f"{path}: no such file")


@dataclass
class _Record:
    """One NDATA/DDATA to publish: metric samples, each with its own time."""

    device: bool
    samples: tuple[Sample, ...]
    historical: bool = False
    t_queued: float = field(default_factory=time.monotonic)


@dataclass
class _Link:
    """The MQTT thread's view of one connection (one client, one bdSeq)."""

    bd_seq: int
    connected: bool = False
    failed: str | None = None  # why the broker refused or dropped it
    born: bool = False
    rebirth: bool = False
    unconfirmed: list[_Record] = field(default_factory=list)  # sent, not yet behind a SUBACK
    barriers: dict[int, int] = field(default_factory=dict)  # SUBSCRIBE mid -> records it confirms
    covered: int = 0  # records of ``unconfirmed`` already behind a barrier in flight


class EdgeNode:
    def __init__(self, hub: Hub, host: str, port: int, *, section, cell_name: str) -> None:
        self.hub = hub
        self.host, self.port = host, port
        self.section = section
        node = section.edge_node_id or "".join("_" if c in "/+# " else c for c in cell_name)
        self.topics = Topics(section.group_id, node, section.device_id)
        self.cell_name = cell_name
        self.client_id = section.client_id or f"{section.group_id}-{node}"[:64]
        self.password = _password(section)
        _check_tls_files(section)
        self.commands_enabled = section.commands_enabled
        self.source = f"mqtt:{host}:{port}"
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._flush_timeout_s = 5.0  # how long a stop waits for the broker to take what is kept
        self._buffer: deque[_Record] = deque()
        self._current: dict[str, Sample] = {}  # every device metric's latest value (what a birth carries)
        self._last_snapshot: dict[str, object] = {}
        self._seq = Sequence()
        self._bd_seq = 0
        self._down_since: float | None = time.monotonic()  # not connected and born since then
        self.dropped = 0  # records the full buffer let go (oldest first)
        self.sent = 0  # data messages confirmed by the broker
        self.sessions = 0  # connections that got to a birth
        self._thread: threading.Thread | None = None
        self._task: asyncio.Task | None = None
        self._pending: set = set()
        self._loop: asyncio.AbstractEventLoop | None = None

    @property
    def url(self) -> str:
        scheme = "mqtts" if self.section.tls is not None else "mqtt"
        return f"{scheme}://{self.host}:{self.port} {self.topics.node('NBIRTH')}"

    # ------------------------------------------------------------------ the runner's side
    async def start(self) -> None:
        self._loop = asyncio.get_running_loop()
        c = self.hub.controller
        t_ms = _ms(time.time())
        self._set_current(mt.state_values(c.machine.state), t_ms)
        self._set_current(mt.initial_part_values(), t_ms)
        self._last_snapshot = mt.snapshot_values(self.hub.snapshot())
        self._set_current(self._last_snapshot, t_ms)
        c.machine.add_listener(self._on_state)
        c.part_listeners.append(self._on_part)
        self._thread = threading.Thread(target=self._run, name="mqtt-edge-node", daemon=True)
        self._thread.start()
        self._task = asyncio.create_task(
            self.hub.follow(self._update, refresh_s=_REFRESH_S, log=log, event="mqtt.update_failed"),
            name="mqtt-edge-node",
        )

    async def stop(self, flush_timeout_s: float = 5.0) -> None:
        await cancel_tasks(self._task, self._pending)
        self._task = None
        self._on_snapshot()  # the last counts of the lot
        c = self.hub.controller
        with contextlib.suppress(ValueError):
            c.part_listeners.remove(self._on_part)
        self._flush_timeout_s = flush_timeout_s
        self._stop.set()
        if self._thread is not None:
            await asyncio.to_thread(self._thread.join, flush_timeout_s + 5.0)
        if self.hub.controller.link_alarms.get(BEHIND_ALARM) is not None:
            c.link_alarm(BEHIND_ALARM, None)
        log.info("mqtt.stopped", sent=self.sent, left=len(self._buffer), dropped=self.dropped)

    def _set_current(self, values: dict[str, object], t_ms: int) -> list[Sample]:
        samples = [Sample(name, value, t_ms) for name, value in values.items()]
        for s in samples:
            self._current[s.name] = s
        return samples

    def _enqueue(self, values: dict[str, object], t_s: float) -> None:
        if not values:
            return
        with self._lock:
            samples = self._set_current(values, _ms(t_s))
            self._buffer.append(_Record(True, tuple(samples)))
            while len(self._buffer) > self.section.buffer_messages:
                self._buffer.popleft()
                self.dropped += 1
                if self.dropped == 1 or self.dropped % 1000 == 0:
                    log.warning("mqtt.buffer_full", dropped=self.dropped, kept=self.section.buffer_messages)

    def _on_state(self, _old: State, new: State, _t: float, _duration_s: float) -> None:
        self._enqueue(mt.state_values(new), time.time())

    def _on_part(self, part) -> None:
        self._enqueue(mt.part_values(part), part.t_done_s)

    def _on_snapshot(self, t: PackTags | None = None) -> None:
        t = t if t is not None else self.hub.snapshot()
        values = mt.snapshot_values(t)
        changed = {k: v for k, v in values.items() if self._last_snapshot.get(k) != v}
        self._last_snapshot = values
        self._enqueue(changed, t.t_wall_s)

    async def _update(self, snapshot: PackTags) -> None:
        self._on_snapshot(snapshot)
        self._check_behind()

    def _check_behind(self) -> None:
        """MQTT_BEHIND while the broker has been away, or the oldest message waited, ``behind_alarm_s``."""
        now = time.monotonic()
        with self._lock:
            waiting = len(self._buffer)
            oldest_s = now - self._buffer[0].t_queued if self._buffer else 0.0
        down = self._down_since
        away_s = now - down if down is not None else 0.0
        behind = max(away_s, oldest_s) >= self.section.behind_alarm_s
        c = self.hub.controller
        if behind and BEHIND_ALARM not in c.link_alarms:
            c.link_alarm(
                BEHIND_ALARM,
                f"broker {self.host}:{self.port} away for {away_s:.0f} s; {waiting} messages kept "
                f"(at most {self.section.buffer_messages}), the oldest {oldest_s:.0f} s old",
            )
        elif not behind and BEHIND_ALARM in c.link_alarms:
            c.link_alarm(BEHIND_ALARM, None)

    # ------------------------------------------------------------------ the MQTT thread
    def _client(self, link: _Link):
        import paho.mqtt.client as mqtt

        client = mqtt.Client(
            mqtt.CallbackAPIVersion.VERSION2,
            client_id=self.client_id,
            clean_session=True,
            protocol=mqtt.MQTTv311,
        )
        client.connect_timeout = 5.0
        if self.section.username is not None:
            client.username_pw_set(self.section.username, self.password)
        tls = self.section.tls
        if tls is not None:
            client.tls_set(ca_certs=tls.ca_file, certfile=tls.cert_file, keyfile=tls.key_file)
        now = _ms(time.time())
        death = encode([Sample("bdSeq", link.bd_seq, now)], t_ms=now, seq=None, birth=True)
        client.will_set(self.topics.node("NDEATH"), death, qos=1, retain=False)

        def on_connect(_c, _u, _flags, reason, _props):
            if reason.is_failure:
                link.failed = f"broker refused the connection: {reason}"
            else:
                link.connected = True

        def on_disconnect(_c, _u, _flags, reason, _props):
            link.connected = False
            link.failed = link.failed or f"disconnected: {reason}"

        def on_subscribe(_c, _u, mid, _codes, _props):
            done = link.barriers.pop(mid, None)
            if done:
                del link.unconfirmed[:done]
                link.covered -= done
                self.sent += done
                for m in link.barriers:
                    link.barriers[m] -= done

        client.on_connect = on_connect
        client.on_disconnect = on_disconnect
        client.on_subscribe = on_subscribe
        client.on_message = lambda _c, _u, msg: self._on_message(link, msg.topic, msg.payload)
        return client

    def _run(self) -> None:
        wait_s = _RECONNECT_S[0]
        while not self._stop.is_set():
            link = _Link(self._bd_seq)
            client = None
            try:
                client = self._client(
                    link
                )  # TLS set-up reads the certificates: a bad one is this attempt's failure
                client.connect(self.host, self.port, keepalive=self.section.keepalive_s)
                # the CONNECT is out: the next one carries the next bdSeq in its will, 255 wrapping to 0
                # (Sparkplug 3.0, 6.4.25); an attempt that never reached the broker used none
                self._bd_seq = (self._bd_seq + 1) % SEQ_MODULUS
                self._session(client, link)
            except (OSError, ValueError) as exc:
                link.failed = link.failed or f"{type(exc).__name__}: {exc}"
            if link.born:
                wait_s = _RECONNECT_S[0]
            if client is not None:
                self._lost(client, link)
            else:
                log.warning("mqtt.broker_away", broker=f"{self.host}:{self.port}", reason=link.failed)
            if not self._stop.is_set():
                self._stop.wait(wait_s)
                wait_s = min(wait_s * 2, _RECONNECT_S[1])

    def _session(self, client, link: _Link) -> None:
        import paho.mqtt.client as mqtt

        t_end = None
        while True:
            rc = client.loop(timeout=_LOOP_S)
            if rc != mqtt.MQTT_ERR_SUCCESS or link.failed:
                link.failed = link.failed or f"connection lost ({mqtt.error_string(rc)})"
                return
            if not link.connected:
                if self._stop.is_set():
                    return  # stopping before the broker answered: nothing to say goodbye on
                continue
            if not link.born or link.rebirth:
                self._birth(client, link)
            self._drain(client, link)
            if self._stop.is_set():
                t_end = t_end or time.monotonic() + self._flush_timeout_s
                with self._lock:
                    empty = not self._buffer
                if (empty and not link.unconfirmed) or time.monotonic() > t_end:
                    self._goodbye(client, link)
                    return

    def _birth(self, client, link: _Link) -> None:
        now = time.time()
        t_ms = _ms(now)
        with self._lock:
            for r in self._buffer:
                r.historical = True  # it happened before this birth, which carries the values as they are now
            for r in link.unconfirmed:
                r.historical = True
            device = [self._current[m.name] for m in mt.DEVICE_METRICS]
        if self.commands_enabled:
            device += [Sample(m.name, 0, t_ms) for m in mt.COMMAND_METRICS]
        node = [
            Sample("bdSeq", link.bd_seq, t_ms),
            Sample("Node Control/Rebirth", False, t_ms),
            Sample("Properties/Cell", self.cell_name, t_ms),
        ]
        if not link.born:
            client.subscribe(self.topics.node("NCMD"), qos=1)
            client.subscribe(self.topics.device("DCMD"), qos=1)
        client.publish(self.topics.node("NBIRTH"), encode(node, t_ms=t_ms, seq=self._seq.birth(), birth=True))
        client.publish(
            self.topics.device("DBIRTH"), encode(device, t_ms=t_ms, seq=self._seq.next(), birth=True)
        )
        log.info("mqtt.birth", bd_seq=link.bd_seq, rebirth=link.born, broker=f"{self.host}:{self.port}")
        if not link.born:
            self.sessions += 1
        link.born, link.rebirth = True, False
        self._down_since = None

    def _drain(self, client, link: _Link) -> None:
        while len(link.unconfirmed) < _WINDOW:
            with self._lock:
                if not self._buffer:
                    break
                r = self._buffer.popleft()
            topic = self.topics.device("DDATA") if r.device else self.topics.node("NDATA")
            payload = encode(r.samples, t_ms=_ms(time.time()), seq=self._seq.next(), historical=r.historical)
            link.unconfirmed.append(r)
            info = client.publish(topic, payload, qos=0)
            if info.rc != 0:
                link.failed = f"publish failed (rc {info.rc})"
                return
        if link.covered < len(link.unconfirmed):  # a barrier behind what was sent since the last one
            _rc, mid = client.subscribe(self.topics.node("NCMD"), qos=1)
            if mid is not None:
                link.barriers[mid] = len(link.unconfirmed) - link.covered
                link.covered = len(link.unconfirmed)

    def _goodbye(self, client, link: _Link) -> None:
        """A graceful stop: the NDEATH a host would otherwise get from the broker as the will, then DISCONNECT."""
        now = _ms(time.time())
        info = client.publish(
            self.topics.node("NDEATH"),
            encode([Sample("bdSeq", link.bd_seq, now)], t_ms=now, seq=None, birth=True),
            qos=1,
        )
        t_end = time.monotonic() + 2.0
        while not info.is_published() and time.monotonic() < t_end and link.connected:
            client.loop(timeout=_LOOP_S)
        client.disconnect()
        client.loop(timeout=_LOOP_S)
        link.failed = "stopped"

    def _lost(self, client, link: _Link) -> None:
        """The connection is gone: what the broker did not confirm goes back to the front of the buffer."""
        with contextlib.suppress(Exception):
            client.socket() is not None and client.disconnect()
        with self._lock:
            for r in reversed(link.unconfirmed):
                r.historical = True
                self._buffer.appendleft(r)
            waiting = len(self._buffer)
        if self._down_since is None:
            self._down_since = time.monotonic()
        if link.failed != "stopped":
            log.warning(
                "mqtt.broker_away",
                broker=f"{self.host}:{self.port}",
                reason=link.failed,
                resend=len(link.unconfirmed),
                waiting=waiting,
            )
        link.unconfirmed.clear()

    def _on_message(self, link: _Link, topic: str, payload: bytes) -> None:
        try:
            writes = decode_command(payload)
        except BadCommand as exc:
            log.warning("mqtt.command_refused", topic=topic, reason=str(exc))
            return
        if topic == self.topics.node("NCMD"):
            for m, value in writes:
                if m.name == "Node Control/Rebirth" and value is True:
                    log.info("mqtt.rebirth_requested", topic=topic)
                    link.rebirth = True
            return
        for m, value in writes:
            if not self.commands_enabled:
                log.warning(
                    "mqtt.command_refused", topic=topic, metric=m.name, reason="mqtt.commands_enabled is off"
                )
                continue
            if m.name not in ("Command/CntrlCmd", "Command/UnitMode"):
                log.warning("mqtt.command_refused", topic=topic, metric=m.name, reason="not writable")
                continue
            try:
                what = Command(value) if m.name == "Command/CntrlCmd" else UnitMode(value)
            except ValueError:
                log.warning(
                    "mqtt.command_refused", topic=topic, metric=m.name, value=value, reason="no such number"
                )
                continue
            future = asyncio.run_coroutine_threadsafe(self._command(what), self._loop)
            self._pending.add(future)
            future.add_done_callback(self._pending.discard)

    async def _command(self, what: Command | UnitMode) -> None:
        reason = await self.hub.command(what, self.source)
        log.info("mqtt.command", command=what.label, source=self.source, refused=reason)
