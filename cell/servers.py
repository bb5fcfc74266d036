"""The servers a running cell offers the operator and the line: the web HMI, PackTags over OPC UA and over
Modbus TCP, and the plant's Sparkplug B telemetry (an MQTT client of the plant's broker). They read and command
the runner through one :class:`~cell.ports.hub.Hub`; all run in the runner's event loop but the HMI, which
runs in a thread of its own (through a :class:`~cell.hmi.bridge.HubBridge`).

Which ones run is the cell config's (``hmi:``, ``opcua:``, ``packtags_modbus:``; each ``enabled`` and its
``listen`` address), or ``cell run --hmi / --opcua / --packtags-modbus [HOST:]PORT``, which enable one and
override its address. A bare port binds 127.0.0.1. ``mqtt:`` (``enabled``, ``broker``) or ``cell run --mqtt
HOST:PORT`` names the broker the cell publishes to.
"""

from __future__ import annotations

import asyncio
import contextlib
from collections.abc import AsyncIterator
from dataclasses import dataclass, field

import structlog

from cell.auth import Users
from cell.config import parse_listen
from cell.ports.hub import Hub

log = structlog.get_logger("cell.servers")


@dataclass(frozen=True)
class Listen:
    """Overrides from the command line: None = as the config says."""

    hmi: str | None = None
    opcua: str | None = None
    packtags_modbus: str | None = None
    mqtt: str | None = None  # the broker's HOST:PORT


@dataclass
class Served:
    hub: Hub
    urls: dict[str, str] = field(default_factory=dict)  # server name -> where it listens
    publishing: dict[str, str] = field(default_factory=dict)  # client name -> where it publishes
    remote_commands: bool = False  # a server or client accepts commands (the run waits for them)


def _where(section, override: str | None) -> tuple[str, int] | None:
    if override is not None:
        return parse_listen(override)
    return section.host_port if section.enabled else None


async def _edge_node(hub: Hub, session, where: tuple[str, int]):
    from cell.sparkplug.edge_node import EdgeNode

    node = EdgeNode(hub, *where, section=session.cfg.mqtt, cell_name=session.cfg.name)
    await node.start()
    return node


@contextlib.asynccontextmanager
async def operator_servers(session, listen: Listen = Listen(), *, orders=None) -> AsyncIterator[Served]:
    """Start the enabled servers for ``session`` (a :class:`cell.session.Session`), stop them on exit.
    ``orders``: a served cell's :class:`cell.service.OrderDesk` (the HMI's order form and the MES API)."""
    cfg = session.cfg
    hub = Hub(session.controller, ideal_cycle_s=cfg.hmi.ideal_cycle_s)
    served = Served(hub)
    users = Users(cfg.users)
    async with contextlib.AsyncExitStack() as stack:
        where = _where(cfg.hmi, listen.hmi)
        if where is not None:
            from cell.hmi.app import HmiApp
            from cell.hmi.bridge import HubBridge
            from cell.hmi.limits import Bounds
            from cell.hmi.orders import DeskBridge
            from cell.hmi.server import AsgiServer
            from cell.hmi.studio import StudioSettings

            bounds = Bounds(
                frozenset(cfg.hmi.allowed_hosts), cfg.hmi.max_body_bytes, cfg.hmi.max_requests_per_client
            )
            app = HmiApp(  # served in its own thread: it reaches the runner only through the bridge
                HubBridge(hub, asyncio.get_running_loop()),
                users,
                db_path=session.db_path,
                cell_id=cfg.name,
                session_timeout_s=cfg.hmi.session_timeout_s,
                bounds=bounds,
                studio=StudioSettings.of(cfg),
                orders=None if orders is None else DeskBridge(orders, asyncio.get_running_loop()),
            )
            server = AsgiServer(app.asgi, *where)
            await server.start()
            stack.push_async_callback(server.stop)
            served.urls["hmi"] = f"http://{server.host}:{server.port}/"
        where = _where(cfg.opcua, listen.opcua)
        if where is not None:
            from cell.packtags.opcua_server import PackTagsOpcUa

            opc = PackTagsOpcUa(
                hub,
                users,
                *where,
                policies=cfg.opcua.security_policies,
                certificate_dir=cfg.opcua.certificate_dir,
                tag_id=cfg.name,
            )
            await opc.start()
            stack.push_async_callback(opc.stop)
            served.urls["opcua"] = opc.endpoint
        where = _where(cfg.packtags_modbus, listen.packtags_modbus)
        if where is not None:
            from cell.packtags.modbus_server import PackTagsModbus

            mb = PackTagsModbus(hub, *where, section=cfg.packtags_modbus)
            await mb.start()
            stack.push_async_callback(mb.stop)
            served.urls["packtags_modbus"] = f"modbus-tcp://{mb.host}:{mb.port}"
        where = _where(cfg.mqtt, listen.mqtt)
        if where is not None:
            node = await _edge_node(hub, session, where)
            stack.push_async_callback(node.stop)
            served.publishing["sparkplug"] = node.url
        served.remote_commands = bool(served.urls) or (where is not None and cfg.mqtt.commands_enabled)
        for name, url in served.urls.items():
            log.info("cell.serving", server=name, url=url)
        for name, url in served.publishing.items():
            log.info("cell.publishing", client=name, url=url)
        yield served
