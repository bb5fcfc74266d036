"""PackTags over OPC UA (asyncua) as the OPC 30050 (PackML) information model: the cell's unit is an instance of
``PackMLBaseObjectType`` from the specification's nodeset (``nodesets/Opc.Ua.PackML.NodeSet2.xml``, namespace
:data:`PACKML_NS`), with string NodeIds that do not change (``ns=<urn:washer-cell:packml>;s=WasherCell.Status...``).

What is served where (``cell packtags map --opcua`` prints the whole address space, :data:`SERVED` lists the
optional nodes of the types the cell fills in):

* ``BaseStateMachine`` (Aborting / Aborted / Cleared), its ``MachineState`` (Stopped / Stopping / Clearing /
  Running) and that one's ``ExecuteState`` (Idle ... Complete): each with ``CurrentState`` (+ ``Id`` and
  ``Number``, the PackML state number), ``AvailableStates`` and ``AvailableTransitions`` (the transitions the
  state table and the unit mode allow now), and the command methods (:data:`METHOD_COMMANDS`).
* ``Status``: ``UnitModeCurrent`` (``ProductionMaintenanceModeEnum``), ``UnitSupportedModes``, ``MachSpeed`` /
  ``CurMachSpeed`` (analog items, parts/min), ``EquipmentBlocked`` / ``EquipmentStarved``, ``StateRequested``,
  ``StateChangeInProcess``, ``Parameter[]``, ``Product[]``, ``RemoteParameter[]`` (the cell has no remote units).
* ``Admin``: the counts as ``PackMLCountDataType[]`` (``Count`` this lot, ``AccCount`` every lot of the trace
  DB), ``Alarm[]``, ``Warning[]``, ``AlarmHistory[]``, ``StopReason`` with their extents, the state and mode
  times ([mode, state] arrays, s), ``AccTimeSinceReset``, ``MachDesignSpeed``.
* Methods ``SetUnitMode``, ``SetMachSpeed``, ``SetParameter``, ``SetProduct``; the last two (and Start's own
  ``Parameter[]``) stage a production order that the caller's next Start queues (``cell.packtags.plc_orders``;
  a refused order answers ``BadInvalidArgument``, the reason in ``Command.CommandResult``).
* ``Command`` (this cell's namespace, not OPC 30050): the ISA-TR88 handshake for PLCs that use it. Write
  ``CntrlCmd`` (``cell packml table``) then ``CmdChangeRequest = true`` (or both in one Write); the server
  queues the command, writes ``CommandResult`` and resets ``CmdChangeRequest``. ``UnitMode`` +
  ``UnitModeChangeRequest`` change the mode alike; ``Product`` / ``Parameter`` (TR88 ``Command.Product[]`` /
  ``Command.Parameter[]``) stage a production order as the methods do, and a Start takes and empties them.
  ``Lot`` holds the lot id and the recipe name.

Every command, method or handshake, goes through the hub to the runner's one queue (the same state table and
interlocks decide as for every source); a method the state table refuses answers ``BadInvalidState``.

Security: only user-name logins of the config's users (no anonymous session); endpoints per
``opcua.security_policies`` (by default Basic256Sha256 Sign&Encrypt only, with a self-signed server certificate
made on first start). Viewers may browse, read and subscribe; only operators may call methods or write, and
only the ``Command`` nodes are writable at all.
"""

from __future__ import annotations

import asyncio
import contextvars
import datetime as dt
import functools
import logging
import socket
from pathlib import Path

import structlog
from asyncua import Server, ua
from asyncua.common.callback import CallbackType
from asyncua.common.instantiate_util import _instantiate_node, is_child_present
from asyncua.common.node import Node
from asyncua.crypto.permission_rules import USER_TYPES, PermissionRuleset, User, UserRole
from asyncua.server.user_managers import UserManager
from cryptography.x509.oid import ExtendedKeyUsageOID

from cell.auth import LoginThrottle, Users, clip
from cell.core.packml import MODE_STATES, TRANSITIONS, Command, State, UnitMode, settles_in
from cell.packtags import plc_orders
from cell.ports.alarm_history import HISTORY_SIZE
from cell.ports.hub import Hub, cancel_tasks
from cell.ports.snapshot import AlarmTag, PackTags

log = structlog.get_logger("cell.opcua")
#: how long the server's own stop may take before the connections still open are aborted
STOP_TIMEOUT_S = 5.0
NAMESPACE = "urn:washer-cell:packml"  # the instance's NodeIds; the types' browse names are PACKML_NS
PACKML_NS = "http://opcfoundation.org/UA/PackML/"
NODESET = Path(__file__).with_name("nodesets") / "Opc.Ua.PackML.NodeSet2.xml"
UNIT = "WasherCell"  # the unit's NodeId; every child is UNIT + "." + its browse path
APP_URI = "urn:washer-cell:opcua-server"
PACKML_VERSION = "ISA-TR88.00.02-2015 / OPC 30050 1.01"
ALARM_SLOTS = 8  # Admin.AlarmExtent / WarningExtent: fixed-size arrays, unused entries have Trigger = false
_WRITE = ua.NodeId(ua.ObjectIds.WriteRequest_Encoding_DefaultBinary)
_CALL = ua.NodeId(ua.ObjectIds.CallRequest_Encoding_DefaultBinary)
_POLICIES = {
    "Basic256Sha256_SignAndEncrypt": ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt,
    "Basic256Sha256_Sign": ua.SecurityPolicyType.Basic256Sha256_Sign,
    "None": ua.SecurityPolicyType.NoSecurity,
}
MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # the largest OPC UA message taken from a client, or sent to one
_SECONDS_REFRESH = 1.0  # the state and mode times tick even when nothing else changes
_NO_TIME = dt.datetime(1601, 1, 1, tzinfo=dt.UTC)  # OPC UA's "no date" (DateTime 0)

#: Optional nodes of the PackML types the cell fills in (instance path -> type browse name -> children).
#: Not served: RemoteCommand, SetInterlock (no remote units, no interlock from the line), MaterialInterlocked,
#: UnitModeRequested / UnitModeChangeInProcess, Admin.Parameter.
SERVED: dict[str, tuple[str, tuple[str, ...]]] = {
    "": ("PackMLBaseObjectType", ("PackMLVersion", "TagID")),
    "Status": (
        "PackMLStatusObjectType",
        ("StateRequested", "StateChangeInProcess", "Parameter", "Product", "RemoteParameter"),
    ),
    "Admin": (
        "PackMLAdminObjectType",
        (
            "ProdProcessedCount",
            "ProdDefectiveCount",
            "ProdConsumedCount",
            "Alarm",
            "AlarmExtent",
            "Warning",
            "WarningExtent",
            "AlarmHistory",
            "AlarmHistoryExtent",
            "StopReason",
            "StopReasonExtent",
            "StateCurrentTime",
            "StateCumulativeTime",
            "ModeCurrentTime",
            "ModeCumulativeTime",
            "AccTimeSinceReset",
            "MachDesignSpeed",
        ),
    ),
    "BaseStateMachine": ("PackMLBaseStateMachineType", ("Abort", "Clear")),
    "BaseStateMachine.MachineState": ("PackMLMachineStateMachineType", ("Stop", "Reset")),
    "BaseStateMachine.MachineState.ExecuteState": (
        "PackMLExecuteStateMachineType",
        ("Reset", "Start", "Hold", "Unhold", "Suspend", "Unsuspend", "ToComplete"),
    ),
}
_MACHINES = (
    "BaseStateMachine",
    "BaseStateMachine.MachineState",
    "BaseStateMachine.MachineState.ExecuteState",
)

#: The command methods of the three state machines (OPC 30050 6.3.6-6.3.8) and the PackML command each queues.
METHOD_COMMANDS: dict[str, Command] = {
    "BaseStateMachine.Abort": Command.ABORT,
    "BaseStateMachine.Clear": Command.CLEAR,
    "BaseStateMachine.MachineState.Stop": Command.STOP,
    "BaseStateMachine.MachineState.Reset": Command.RESET,
    **{
        f"BaseStateMachine.MachineState.ExecuteState.{name}": cmd
        for name, cmd in (
            ("Reset", Command.RESET),
            ("Start", Command.START),
            ("Hold", Command.HOLD),
            ("Unhold", Command.UNHOLD),
            ("Suspend", Command.SUSPEND),
            ("Unsuspend", Command.UNSUSPEND),
            ("ToComplete", Command.COMPLETE),
        )
    },
}

_ABORT_FAMILY = frozenset({State.ABORTING, State.ABORTED})
_STOP_FAMILY = frozenset({State.STOPPED, State.STOPPING, State.CLEARING})


def state_path(state: State) -> tuple[str, str | None, str | None]:
    """Where a PackML state sits in the nested OPC 30050 machines: (BaseStateMachine, MachineState,
    ExecuteState) current states, None where that machine is not active."""
    if state in _ABORT_FAMILY:
        return (state.label, None, None)
    if state in _STOP_FAMILY:
        return ("Cleared", state.label, None)
    return ("Cleared", "Running", state.label)


def possible_destinations(state: State, mode: UnitMode, commands: tuple[Command, ...]) -> list[State]:
    """Where the rows of the state table that may fire now lead: commands the unit accepts (state table, mode,
    interlocks: ``commands``), machine events whose destination the mode uses."""
    return [
        r.dest
        for r in TRANSITIONS
        if r.source == state
        and (r.trigger in commands if isinstance(r.trigger, Command) else r.dest in MODE_STATES[mode])
    ]


#: EUInformation (OPC 10000-8 5.6.3, UNECE Recommendation 20 common codes): H87 piece, P1 percent; parts/min
#: has no common code of its own (UnitId -1: "not available").
_UNECE = "http://www.opcfoundation.org/UA/units/un/cefact"
_UNITS: dict[str, tuple[str | None, str, str]] = {
    "parts": ("H87", "pcs", "piece"),
    "%": ("P1", "%", "percent"),
    "parts/min": (None, "parts/min", "parts per minute"),
    "": (None, "", ""),
}


def eu_information(unit: str) -> ua.EUInformation:
    code, symbol, name = _UNITS[unit]
    unit_id = -1 if code is None else int.from_bytes(code.rjust(3, "\0").encode(), "big")
    return ua.EUInformation(
        NamespaceUri=_UNECE,
        UnitId=unit_id,
        DisplayName=ua.LocalizedText(symbol),
        Description=ua.LocalizedText(name),
    )


_CATEGORY = {"fault": 1, "warning": 2}  # PackMLAlarmDataType.Category (user defined): 1 fault, 2 warning
_caller: contextvars.ContextVar[str | None] = contextvars.ContextVar("opcua_caller", default=None)


class _Rules(PermissionRuleset):
    """Operators may call methods and write (the Command nodes: nothing else is writable); viewers read,
    browse, subscribe. Both log in with asyncua's User role (its Admin role would bypass the nodes' access
    levels). The user of the request being admitted is kept for the method it calls (its source)."""

    _read = frozenset(map(ua.NodeId, USER_TYPES)) - {_WRITE}

    def __init__(self, users: Users) -> None:
        self.users = users

    def check_validity(self, user, action_type_id, body):
        _caller.set(getattr(user, "name", None))  # the request is processed in this task right after
        if user is None or user.role != UserRole.User:
            return False
        if action_type_id in (_WRITE, _CALL):
            return self.users.may_command(user.name)
        return action_type_id in self._read


class _Logins(UserManager):
    """User-name logins, throttled: asyncua does not hand the peer's address to a user manager, so failures
    are counted per name and, with a higher bound, for the server as a whole (a password check is ~20 ms of
    the runner's loop; invented names must not buy unlimited ones)."""

    def __init__(self, users: Users) -> None:
        self.users = users
        self.per_name = LoginThrottle()
        self.overall = LoginThrottle(max_failures=30)

    def get_user(self, iserver, username=None, password=None, certificate=None):
        if self.per_name.locked(username, None) or self.overall.locked("", None):
            return None
        user = self.users.check(username, password) if username else None
        if user is None:
            log.warning("opcua.login_refused", user=clip(username))
            for key in self.per_name.failed(username, None) + self.overall.failed("", None):
                log.warning("opcua.login_locked", key=key, lockout_s=self.per_name.lockout_s)
            return None
        self.per_name.succeeded(username)
        return User(role=UserRole.User, name=user.name)


class PackTagsOpcUa:
    def __init__(
        self,
        hub: Hub | None,
        users: Users,
        host: str,
        port: int,
        *,
        policies: list[str] = ("Basic256Sha256_SignAndEncrypt",),
        certificate_dir: str | Path = "out/opcua-pki",
        tag_id: str = "washer-cell",
    ) -> None:
        self.hub = hub
        self.users = users
        self.host, self.port = host, port
        self.policies = list(policies)
        self.certificate_dir = Path(certificate_dir)
        self.tag_id = tag_id
        self.server = Server(user_manager=_Logins(users))
        # asyncua accepts 100 MB messages by default; PackTags requests and replies are a few kB, and a client
        # must not make the cell buffer that much (chunks stay 64 KiB)
        from asyncua.common.connection import TransportLimits

        self.server.limits = TransportLimits(
            max_recv_buffer=65535,
            max_send_buffer=65535,
            max_chunk_count=-(-MAX_MESSAGE_BYTES // 65535),
            max_message_size=MAX_MESSAGE_BYTES,
        )
        self._task: asyncio.Task | None = None
        self._pending: set[asyncio.Task] = set()
        self._types: dict[str, Node] = {}
        self._states: dict[str, dict[str, tuple[ua.NodeId, int]]] = {}  # machine -> state -> (NodeId, number)
        self._transitions: dict[str, dict[tuple[str, str], ua.NodeId]] = {}  # machine -> (from, to) -> NodeId
        self._last: dict[str, ua.Variant] = {}  # written values: only changes are written again

    @property
    def endpoint(self) -> str:
        return f"opc.tcp://{self.host}:{self.port}/washer-cell/"

    # ------------------------------------------------------------------ lifecycle
    async def start(self) -> None:
        logging.getLogger("asyncua").setLevel(logging.WARNING)  # its INFO lines would flood the run's log
        srv = self.server
        if self.port == 0:  # any free port (tests): the endpoint URL must name the real one
            with socket.socket() as probe:
                probe.bind((self.host, 0))
                self.port = probe.getsockname()[1]
        await srv.init()
        srv.set_endpoint(self.endpoint)
        srv.set_server_name("washer-cell PackTags")
        await srv.set_application_uri(APP_URI)
        srv.set_identity_tokens([ua.UserNameIdentityToken])
        srv.set_security_policy([_POLICIES[p] for p in self.policies], permission_ruleset=_Rules(self.users))
        if any(p != "None" for p in self.policies):
            key, cert = await self._certificate()
            await srv.load_certificate(str(cert))
            await srv.load_private_key(str(key))
        await self.build()
        self._link_methods()
        srv.subscribe_server_callback(CallbackType.PostWrite, self._after_write)
        await self._update(self.hub.snapshot())
        await srv.start()
        self._task = asyncio.create_task(
            self.hub.follow(self._update, refresh_s=_SECONDS_REFRESH, log=log, event="opcua.update_failed"),
            name="opcua-packtags",
        )

    async def stop(self) -> None:
        await cancel_tasks(self._task, self._pending)
        self._task = None
        try:
            await asyncio.wait_for(self.server.stop(), STOP_TIMEOUT_S)
        except TimeoutError:
            # asyncua closes its clients' transports, then waits in asyncio's Server.wait_closed() until every
            # connection is gone: a client that connected meanwhile (a reconnecting one) keeps it waiting
            bserver = self.server.bserver
            left = list(bserver.iserver.asyncio_transports) if bserver is not None else []
            for transport in left:
                transport.abort()
            log.warning("opcua.stop_timeout", after_s=STOP_TIMEOUT_S, connections_aborted=len(left))
        except Exception as exc:  # noqa: BLE001 - the cell stops whatever its OPC UA server does
            log.warning("opcua.stop_failed", error=str(exc))

    async def _certificate(self) -> tuple[Path, Path]:
        from asyncua.crypto.cert_gen import setup_self_signed_certificate

        self.certificate_dir.mkdir(parents=True, exist_ok=True)
        key, cert = self.certificate_dir / "server-key.pem", self.certificate_dir / "server-cert.der"
        await setup_self_signed_certificate(
            key,
            cert,
            APP_URI,
            self.host,
            [ExtendedKeyUsageOID.SERVER_AUTH],
            {"commonName": "washer-cell PackTags", "organizationName": "washer-cell"},
        )
        return key, cert

    # ------------------------------------------------------------------ address space
    def node(self, path: str) -> Node:
        """The instance node at ``path`` below the unit ("" is the unit itself)."""
        return self.server.get_node(ua.NodeId(f"{UNIT}.{path}" if path else UNIT, self._ns))

    async def build(self) -> Node:
        """Load the PackML nodeset and make the unit (the server need not listen: ``cell packtags map``)."""
        srv = self.server
        self._ns = await srv.register_namespace(NAMESPACE)
        await srv.import_xml(str(NODESET))
        self._pml = await srv.get_namespace_index(PACKML_NS)
        await srv.load_data_type_definitions()  # the PackML structures become ua.PackMLCountDataType, ...
        await self._deprecate_dictionaries()
        for name, (type_name, _) in SERVED.items():
            parent = srv.nodes.base_object_type
            if type_name.endswith("StateMachineType"):
                parent = srv.get_node(ua.ObjectIds.FiniteStateMachineType)
            self._types[name] = await parent.get_child(f"{self._pml}:{type_name}")
        unit = await srv.nodes.objects.add_object(
            ua.NodeId(UNIT, self._ns),
            ua.QualifiedName(UNIT, self._ns),
            self._types[""].nodeid,
            instantiate_optional=False,
        )
        for path, (_, names) in SERVED.items():
            await self._add_declared(self.node(path), self._types[path], names)
        for machine in _MACHINES:
            await self._index_machine(machine)
            current = self.node(f"{machine}.CurrentState")
            number = ua.NodeId(f"{UNIT}.{machine}.CurrentState.Number", self._ns)
            await current.add_property(number, "Number", ua.Variant(0, ua.VariantType.UInt32))
        for speed in ("Status.MachSpeed", "Status.CurMachSpeed"):
            await self.node(speed).add_property(
                ua.NodeId(f"{UNIT}.{speed}.EngineeringUnits", self._ns),
                "EngineeringUnits",
                ua.Variant(eu_information("parts/min"), ua.VariantType.ExtensionObject),
            )
        enum = await srv.nodes.enum_data_type.get_child(f"{self._pml}:ProductionMaintenanceModeEnum")
        self._mode_enum = enum.nodeid
        await self.node("Status.UnitModeCurrent").write_attribute(
            ua.AttributeIds.DataType, ua.DataValue(ua.Variant(enum.nodeid, ua.VariantType.NodeId))
        )
        await self._own_nodes(unit)
        return unit

    async def _deprecate_dictionaries(self) -> None:
        """Mark the nodeset's OPC UA 1.03 type dictionary ``Deprecated`` (OPC 10000-5 5.6.3): it predates that
        property, and every PackML structure has its DataTypeDefinition. Clients (node-opcua) otherwise take the
        server for a 1.03 one and read every type of it before they decode one structure."""
        type_system = self.server.get_node(ua.ObjectIds.OPCBinarySchema_TypeSystem)
        for desc in await type_system.get_children_descriptions():
            if desc.BrowseName.NamespaceIndex != self._pml:
                continue
            dictionary = self.server.get_node(desc.NodeId)
            if not await is_child_present(dictionary, ua.QualifiedName("Deprecated", 0)):
                await dictionary.add_property(
                    ua.NodeId(f"{UNIT}.TypeDictionary.Deprecated", self._ns),
                    "Deprecated",
                    ua.Variant(True, ua.VariantType.Boolean),
                )

    async def _add_declared(self, node: Node, type_node: Node, names: tuple[str, ...]) -> None:
        """Instantiate the optional children ``names`` the type declares (asyncua instantiates an object's
        optional children only from its own declaration, not from its type's)."""
        for desc in await type_node.get_children_descriptions():
            if desc.BrowseName.Name in names and not await is_child_present(node, desc.BrowseName):
                await _instantiate_node(
                    node.session,
                    self.server.get_node(desc.NodeId),
                    node.nodeid,
                    desc,
                    ua.NodeId(f"{node.nodeid.Identifier}.{desc.BrowseName.Name}", self._ns),
                    desc.BrowseName,
                    instantiate_optional=False,
                )

    async def _index_machine(self, machine: str) -> None:
        """The states and transitions of the machine's type (the instance points at them)."""
        states: dict[str, tuple[ua.NodeId, int]] = {}
        transitions: dict[tuple[str, str], ua.NodeId] = {}
        for child in await self._types[machine].get_children():
            type_def = await child.read_type_definition()
            name = (await child.read_browse_name()).Name
            if type_def in (ua.NodeId(ua.ObjectIds.StateType), ua.NodeId(ua.ObjectIds.InitialStateType)):
                number = await (await child.get_child("0:StateNumber")).read_value()
                states[name] = (child.nodeid, int(number))
            elif type_def == ua.NodeId(ua.ObjectIds.TransitionType):
                ends = []
                for ref in (ua.ObjectIds.FromState, ua.ObjectIds.ToState):
                    (end,) = await child.get_referenced_nodes(refs=ref, direction=ua.BrowseDirection.Forward)
                    ends.append((await end.read_browse_name()).Name)
                transitions[(ends[0], ends[1])] = child.nodeid
        self._states[machine], self._transitions[machine] = states, transitions
        await self._write(
            f"{machine}.AvailableStates", [n for n, _ in states.values()], ua.VariantType.NodeId
        )

    async def _own_nodes(self, unit: Node) -> None:
        """The TR88 handshake and the lot, in this cell's namespace."""
        V = ua.VariantType
        structures = self.server.get_node(ua.ObjectIds.Structure)
        command = await unit.add_object(
            ua.NodeId(f"{UNIT}.Command", self._ns), ua.QualifiedName("Command", self._ns)
        )
        for name, value, vtype, writable in (
            ("CntrlCmd", 0, V.Int32, True),
            ("CmdChangeRequest", False, V.Boolean, True),
            ("UnitMode", int(UnitMode.PRODUCTION), V.Int32, True),
            ("UnitModeChangeRequest", False, V.Boolean, True),
            ("MachSpeed", 0.0, V.Float, True),
            ("CommandResult", "", V.String, False),
        ):
            node = await command.add_variable(
                ua.NodeId(f"{UNIT}.Command.{name}", self._ns),
                ua.QualifiedName(name, self._ns),
                ua.Variant(value, vtype),
            )
            if writable:
                await node.set_writable()
        for name, type_name in (
            ("Product", "PackMLProductDataType"),
            ("Parameter", "PackMLDescriptorDataType"),
        ):
            # TR88 Command.Product[] / Command.Parameter[]: a production order's fields (cell.packtags.plc_orders)
            data_type = await structures.get_child(f"{self._pml}:{type_name}")
            node = await command.add_variable(
                ua.NodeId(f"{UNIT}.Command.{name}", self._ns),
                ua.QualifiedName(name, self._ns),
                ua.Variant([], V.ExtensionObject),
                datatype=data_type.nodeid,
            )
            await node.write_attribute(
                ua.AttributeIds.ValueRank, ua.DataValue(ua.Variant(ua.ValueRank.OneDimension, V.Int32))
            )
            await node.set_writable()
        lot = await unit.add_object(ua.NodeId(f"{UNIT}.Lot", self._ns), ua.QualifiedName("Lot", self._ns))
        for name in ("LotID", "Recipe"):
            await lot.add_variable(
                ua.NodeId(f"{UNIT}.Lot.{name}", self._ns),
                ua.QualifiedName(name, self._ns),
                ua.Variant("", V.String),
            )

    def _link_methods(self) -> None:
        for path, cmd in METHOD_COMMANDS.items():
            self.server.link_method(self.node(path), functools.partial(self._command_method, cmd))
        self.server.link_method(self.node("SetUnitMode"), self._set_unit_mode)
        self.server.link_method(self.node("SetMachSpeed"), self._set_mach_speed)
        self.server.link_method(self.node("SetParameter"), self._set_parameter)
        self.server.link_method(self.node("SetProduct"), self._set_product)

    # ------------------------------------------------------------------ status out
    async def _write(self, path: str, value, vtype: ua.VariantType) -> None:
        variant = ua.Variant(value, vtype)
        if self._last.get(path) == variant:
            return
        self._last[path] = variant
        await self.server.write_attribute_value(self.node(path).nodeid, ua.DataValue(variant))

    def _alarm(self, a: AlarmTag | None):
        if a is None:  # an unused entry of a fixed-size array
            return ua.PackMLAlarmDataType(
                ID=0, Value=0, Message="", Category=0, DateTime=_NO_TIME, AckDateTime=_NO_TIME, Trigger=False
            )
        return ua.PackMLAlarmDataType(
            ID=a.number,
            Value=a.alarm_id,
            Message=f"{a.code}: {a.message} -> {a.action}",
            Category=_CATEGORY.get(a.category, 3),
            DateTime=_utc(a.raised_t_s),
            AckDateTime=_utc(a.acked_t_s),
            Trigger=a.active,
        )

    def _descriptors(self, t: PackTags) -> list:
        out = []
        for p in t.parameters:
            try:
                value = float(p.value)
            except ValueError:
                continue  # Recipe and Lot are names (Lot/), not numbers
            out.append(
                ua.PackMLDescriptorDataType(ID=p.id, Name=p.name, Unit=eu_information(p.unit), Value=value)
            )
        return out

    async def _update(self, t: PackTags) -> None:
        V = ua.VariantType
        path = state_path(t.state)
        for machine, current in zip(_MACHINES, path, strict=True):
            states = self._states[machine]
            nodeid, number = states[current] if current else (ua.NodeId(), 0)
            await self._write(f"{machine}.CurrentState", ua.LocalizedText(current or ""), V.LocalizedText)
            await self._write(f"{machine}.CurrentState.Id", nodeid, V.NodeId)
            await self._write(f"{machine}.CurrentState.Number", number, V.UInt32)
        available: dict[str, list[ua.NodeId]] = {m: [] for m in _MACHINES}
        for dst in possible_destinations(t.state, t.unit_mode, t.available_commands):
            for machine, a, b in zip(_MACHINES, path, state_path(dst), strict=True):
                move = self._transitions[machine].get((a, b)) if a and b and a != b else None
                if move is not None and move not in available[machine]:
                    available[machine].append(move)
        for machine, moves in available.items():
            await self._write(f"{machine}.AvailableTransitions", moves, V.NodeId)

        speed_high = t.design_speed_ppm or 60.0  # no nameplate speed configured: a scale of one part a second
        EO = V.ExtensionObject
        params = self._descriptors(t)
        faults, warnings = t.faults, t.warnings
        stop = t.alarms[0] if t.stop_reason and t.alarms else None
        mode, state = int(t.unit_mode), int(t.state)
        n_modes, n_states = max(UnitMode) + 1, max(State) + 1
        values = {
            "Status.UnitModeCurrent": (mode, V.Int32),
            "Status.UnitSupportedModes": (self._mode_enum, V.NodeId),
            "Status.StateRequested": (int(settles_in(t.state)), V.Int32),
            "Status.StateChangeInProcess": (settles_in(t.state) != t.state, V.Boolean),
            "Status.MachSpeed": (float(t.mach_speed_ppm), V.Float),
            "Status.CurMachSpeed": (float(t.cur_mach_speed_ppm), V.Float),
            "Status.MachSpeed.EURange": (ua.Range(Low=0.0, High=speed_high), EO),
            "Status.CurMachSpeed.EURange": (ua.Range(Low=0.0, High=speed_high), EO),
            "Status.EquipmentBlocked": (t.blocked, V.Boolean),
            "Status.EquipmentStarved": (t.starved, V.Boolean),
            "Status.Parameter": (params, EO),
            # the recipe's number of plc_orders.products (0: none), its name in Lot.Recipe
            "Status.Product": (
                [
                    ua.PackMLProductDataType(
                        ProductID=self._product_id(t.recipe), ProcessVariables=params, Ingredients=[]
                    )
                ],
                EO,
            ),
            "Status.RemoteParameter": ([], EO),
            "Admin.ProdProcessedCount": (_count("washers processed", t.processed, t.acc_processed), EO),
            "Admin.ProdDefectiveCount": (_count("washers rejected", t.defective, t.acc_defective), EO),
            "Admin.ProdConsumedCount": (
                _count("washers taken from the feeder", t.consumed, t.acc_consumed),
                EO,
            ),
            "Admin.Alarm": ([self._alarm(a) for a in _slots(faults)], EO),
            "Admin.AlarmExtent": (ALARM_SLOTS, V.Int32),
            "Admin.Warning": ([self._alarm(a) for a in _slots(warnings)], EO),
            "Admin.WarningExtent": (ALARM_SLOTS, V.Int32),
            "Admin.AlarmHistory": ([self._alarm(a) for a in t.alarm_history], EO),
            "Admin.AlarmHistoryExtent": (HISTORY_SIZE, V.Int32),
            "Admin.StopReason": (self._alarm(stop), EO),
            "Admin.StopReasonExtent": (1, V.Int32),
            "Admin.StateCurrentTime": (
                [
                    [int(t.state_current_time_s) if (m, s) == (mode, state) else 0 for s in range(n_states)]
                    for m in range(n_modes)
                ],
                V.Int32,
            ),
            "Admin.StateCumulativeTime": (
                [[int(x) for x in row] for row in t.state_cumulative_s] or [[0] * n_states] * n_modes,
                V.Int32,
            ),
            "Admin.ModeCurrentTime": (
                [int(t.mode_current_time_s) if m == mode else 0 for m in range(n_modes)],
                V.Int32,
            ),
            "Admin.ModeCumulativeTime": (
                [int(sum(row)) for row in t.state_cumulative_s] or [0] * n_modes,
                V.Int32,
            ),
            "Admin.AccTimeSinceReset": (int(t.acc_time_s), V.Int32),
            "Admin.MachDesignSpeed": (float(t.design_speed_ppm), V.Float),
            "PackMLVersion": (PACKML_VERSION, V.String),
            "TagID": (self.tag_id, V.String),
            "Lot.LotID": (t.lot_id, V.String),
            "Lot.Recipe": (t.recipe, V.String),
        }
        for key, (value, vtype) in values.items():
            await self._write(key, value, vtype)

    def _product_id(self, recipe: str) -> int:
        return self.hub.plc_orders.product_id(recipe) if self.hub.plc_orders is not None else 0

    # ------------------------------------------------------------------ methods in
    @staticmethod
    def _source() -> str:
        return f"opcua:{_caller.get() or 'unknown'}"

    async def _queue(self, what: Command | UnitMode, source: str) -> tuple[str, ua.StatusCode | None]:
        """Perform ``what`` for ``source``: (CommandResult text, None or the Bad StatusCode of a refusal). A Start
        after SetProduct / SetParameter queues the staged order instead (cell.packtags.plc_orders)."""
        outcome = await self.hub.start_order(source) if what is Command.START else None
        if outcome is not None:
            for key in ("Product", "Parameter"):  # taken, whatever came of them
                self._last.pop(f"Command.{key}", None)
                await self._write(f"Command.{key}", [], ua.VariantType.ExtensionObject)
            result = f"Start: {outcome.text}"
            bad = None if outcome.order is not None else ua.StatusCode(ua.StatusCodes.BadInvalidArgument)
        else:
            reason = await self.hub.command(what, source)
            result = f"refused: {reason}" if reason else f"{what.label}: done"
            bad = ua.StatusCode(ua.StatusCodes.BadInvalidState) if reason else None
        await self._write("Command.CommandResult", result, ua.VariantType.String)
        return result, bad

    async def _command_method(
        self, cmd: Command, parent: ua.NodeId, *args: ua.Variant
    ) -> ua.StatusCode | list:
        source = self._source()
        if cmd is Command.START and args and args[0].Value:  # Start(Parameter[]), OPC 30050 6.7.10
            staged = self._order_parameters(args[0].Value)
            if staged is None:
                return ua.StatusCode(ua.StatusCodes.BadInvalidArgument)
            self.hub.stage_order(staged, source)
        result, bad = await self._queue(cmd, source)
        log.info("opcua.method", command=cmd.label, source=source, result=result)
        return bad if bad is not None else []

    async def _set_unit_mode(self, parent, requested: ua.Variant) -> ua.StatusCode | list:
        try:
            mode = UnitMode(int(requested.Value))
        except (TypeError, ValueError):
            return ua.StatusCode(ua.StatusCodes.BadInvalidArgument)
        result, bad = await self._queue(mode, self._source())
        log.info("opcua.method", command="SetUnitMode", mode=mode.label, source=self._source(), result=result)
        return bad if bad is not None else []

    async def _set_mach_speed(self, parent, requested: ua.Variant) -> ua.StatusCode | list:
        ppm = float(requested.Value)
        if not 0.0 <= ppm < float("inf"):
            return ua.StatusCode(ua.StatusCodes.BadOutOfRange)
        self.hub.set_mach_speed(ppm, self._source())
        return []

    @staticmethod
    def _order_parameters(descriptors) -> dict[str, float] | None:
        """The order fields of PackMLDescriptorDataType[] by their IDs (:data:`plc_orders.ORDER_TAGS`), or None
        when one ID is not an order parameter (then nothing is taken)."""
        if not isinstance(descriptors, list) or any(
            getattr(p, "ID", None) not in plc_orders.BY_PARAMETER_ID or not isinstance(p.Value, float | int)
            for p in descriptors
        ):
            return None
        return {plc_orders.BY_PARAMETER_ID[p.ID].field: float(p.Value) for p in descriptors}

    async def _set_parameter(self, parent, parameters: ua.Variant) -> ua.StatusCode | list:
        staged = self._order_parameters(parameters.Value or [])
        if staged is None:
            return ua.StatusCode(ua.StatusCodes.BadInvalidArgument)
        self.hub.stage_order(staged, self._source())
        return []

    @classmethod
    def _product_fields(cls, products) -> dict[str, float] | None:
        """The order fields of a PackMLProductDataType[] of one product (the cell makes one at a time): its
        ProductID and the order parameters among its ProcessVariables; None when it is not that."""
        if not isinstance(products, list) or len(products) != 1:
            return None
        product_id = getattr(products[0], "ProductID", None)
        staged = cls._order_parameters(getattr(products[0], "ProcessVariables", None) or [])
        if not isinstance(product_id, int) or staged is None:
            return None
        return {"recipe": float(product_id), **staged}

    async def _set_product(self, parent, products: ua.Variant) -> ua.StatusCode | list:
        staged = self._product_fields(products.Value or [])
        if staged is None:
            return ua.StatusCode(ua.StatusCodes.BadInvalidArgument)
        self.hub.stage_order(staged, self._source())
        return []

    # ------------------------------------------------------------------ the TR88 handshake
    async def _after_write(self, event, dispatcher=None) -> None:
        if not event.is_external:
            return
        source = f"opcua:{getattr(event.user, 'name', None) or 'unknown'}"
        prefix = f"{UNIT}.Command."
        written = [
            wv.NodeId.Identifier[len(prefix) :]
            for wv, status in zip(event.request_params.NodesToWrite, event.response_params, strict=False)
            if status.is_good()
            and isinstance(wv.NodeId.Identifier, str)
            and wv.NodeId.Identifier.startswith(prefix)
        ]
        if "MachSpeed" in written:
            self.hub.set_mach_speed(await self.node("Command.MachSpeed").read_value(), source)
        for key, fields in (("Product", self._product_fields), ("Parameter", self._order_parameters)):
            if key in written:  # the TR88 tags of an order, staged for the next Start
                value = await self.node(f"Command.{key}").read_value()
                staged = fields(value) if value else {}
                if staged is None:
                    why = "one PackMLProductDataType" if key == "Product" else "PackMLDescriptorDataType[]"
                    refusal = f"refused: Command.{key} is not {why} of order parameters (cell packtags map)"
                    await self._write("Command.CommandResult", refusal, ua.VariantType.String)
                elif staged:
                    self.hub.stage_order(staged, source)
        for key in ("CmdChangeRequest", "UnitModeChangeRequest"):
            if key in written and await self.node(f"Command.{key}").read_value():
                task = asyncio.create_task(self._change_request(key, source))
                self._pending.add(task)
                task.add_done_callback(self._pending.discard)

    async def _change_request(self, key: str, source: str) -> None:
        if key == "CmdChangeRequest":
            raw, kind = await self.node("Command.CntrlCmd").read_value(), Command
        else:
            raw, kind = await self.node("Command.UnitMode").read_value(), UnitMode
        try:
            what = kind(raw)
        except ValueError:
            what = None
        if what is None:
            result = f"refused: {raw} is no {'CntrlCmd' if kind is Command else 'UnitMode'}"
            await self._write("Command.CommandResult", result, ua.VariantType.String)
        else:
            result, _ = await self._queue(what, source)
        log.info("opcua.command", request=key, value=raw, source=source, result=result)
        # handshake: the request has been taken (written directly: a client wrote it, the cache does not know)
        self._last.pop(f"Command.{key}", None)
        await self._write(f"Command.{key}", False, ua.VariantType.Boolean)


def _count(name: str, count: int, acc_count: int) -> list:
    """A PackMLCountDataType[] of the one material the cell handles (washers)."""
    return [
        ua.PackMLCountDataType(ID=1, Name=name, Unit=eu_information("parts"), Count=count, AccCount=acc_count)
    ]


def _slots(alarms: tuple[AlarmTag, ...]) -> list[AlarmTag | None]:
    """The first ALARM_SLOTS alarms, padded with None to the fixed array size."""
    return [alarms[i] if i < len(alarms) else None for i in range(ALARM_SLOTS)]


def _utc(t_s: float | None) -> dt.datetime:
    return _NO_TIME if t_s is None else dt.datetime.fromtimestamp(t_s, dt.UTC)


# ---------------------------------------------------------------------------------------------- the map
async def _address_space() -> list[tuple[int, str, str, str, str, str]]:
    """(depth, browse name, node class, type or data type, access, NodeId) of the unit's nodes."""
    srv = PackTagsOpcUa(None, Users([]), "127.0.0.1", 0)
    await srv.server.init()
    unit = await srv.build()
    names = {ns: uri for ns, uri in enumerate(await srv.server.get_namespace_array())}
    prefix = {NAMESPACE: "cell", PACKML_NS: "PackML", "http://opcfoundation.org/UA/": "UA"}
    rows: list[tuple[int, str, str, str, str, str]] = []

    async def name_of(nodeid: ua.NodeId) -> str:
        bn = await srv.server.get_node(nodeid).read_browse_name()
        return bn.Name

    async def walk(node: Node, depth: int) -> None:
        bn = await node.read_browse_name()
        nc = await node.read_node_class()
        kind, access = "", ""
        if nc == ua.NodeClass.Variable:
            kind = await name_of(await node.read_data_type())
            rank = (await node.read_attribute(ua.AttributeIds.ValueRank)).Value.Value
            kind += {1: "[]", 2: "[,]"}.get(rank, "")
            level = (await node.read_attribute(ua.AttributeIds.AccessLevel)).Value.Value
            access = "rw" if level & ua.AccessLevel.CurrentWrite.mask else "r"
        elif nc == ua.NodeClass.Object:
            kind = await name_of(await node.read_type_definition())
        elif nc == ua.NodeClass.Method:
            kind, access = "method", "call"
        ns_label = prefix.get(names.get(bn.NamespaceIndex, ""), str(bn.NamespaceIndex))
        rows.append((depth, f"{ns_label}:{bn.Name}", nc.name, kind, access, str(node.nodeid.Identifier)))
        children = await node.get_children(refs=ua.ObjectIds.HierarchicalReferences)
        for child in sorted(children, key=lambda c: str(c.nodeid.Identifier)):
            if child.nodeid.NamespaceIndex == srv._ns:  # the instance only, not the types it points at
                await walk(child, depth + 1)

    await walk(unit, 0)
    return rows


def format_address_space() -> str:
    """The OPC UA address space of the unit as text (``cell packtags map --opcua``)."""
    rows = asyncio.run(_address_space())
    table = [("browse name", "class", "type / data type", "access", f"NodeId (ns={NAMESPACE};s=...)")]
    table += [("  " * d + name, nc, kind, acc, nid) for d, name, nc, kind, acc, nid in rows]
    w = [max(len(r[i]) for r in table) for i in range(4)]
    return "\n".join("  ".join(c.ljust(w[i]) for i, c in enumerate(r[:4])) + "  " + r[4] for r in table)
