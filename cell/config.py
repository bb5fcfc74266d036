"""Cell configuration: which devices (real or simulated) and where they are, the taught poses, the
workspace envelope and the calibration file. One YAML file per cell, validated like recipes.

A recipe describes the part and is portable between cells; the cell config describes one physical cell
and never travels with a recipe. Relative paths in the file (calibration, model) are relative to the file.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from adapters.protocols import Pose
from cell.auth import ROLES
from cell.core import interlocks as il
from cell.core.packml import Command
from cell.errors import ConfigError
from cell.schema_errors import cross_error, format_validation_error
from inputs.files import read_text_limited
from inputs.yaml_text import MAX_CONFIG_BYTES, load_yaml_text

SCHEMA_VERSION = 1
CELLS_DIR = Path(__file__).resolve().parents[1] / "cells"

PoseList = Annotated[
    tuple[float, float, float, float, float, float], Field(description="x, y, z mm, yaw, pitch, roll deg")
]


class _Section(BaseModel):
    # allow_inf_nan=False: a pose, frame or limit of nan/inf is never meant (YAML spells them .nan, .inf)
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class SimDevice(_Section):
    kind: Literal["sim"]


class AnyfeedDevice(_Section):
    kind: Literal["anyfeed"]
    port: str = Field(description="serial device path (/dev/ttyUSB0) or socket://host:port")
    timeout_margin_s: float = Field(default=2.0, gt=0, le=60)
    settle_s: float = Field(
        default=0.25,
        ge=0,
        le=10,
        description="wait after each feeder motion before the image is taken: the parts stop bouncing "
        "(a blurred image otherwise); not measured on an SX240, check it",
    )


class VPlusDevice(_Section):
    kind: Literal["vplus"]
    host: str
    port: int = Field(default=1234, ge=1, le=65535)
    legacy: bool = Field(default=False, description="original AdeptServer: no error or state replies")


class GigEDevice(_Section):
    kind: Literal["gige"]
    id: str = Field(description="camera id (serial / Aravis name) or IP address")
    exposure_us: float = Field(default=5000.0, gt=0, le=10_000_000)
    gain: float = Field(default=0.0, ge=0, le=40)
    timeout_s: float = Field(default=2.0, gt=0, le=60)


class ModbusDevice(_Section):
    kind: Literal["modbus"]
    host: str
    port: int = Field(default=502, ge=1, le=65535)
    device_id: int = Field(default=1, ge=0, le=247)
    map: dict[str, Any] = Field(default_factory=dict, description="I/O map: see adapters.modbus_io.IOMap")

    @model_validator(mode="after")
    def _map_valid(self) -> ModbusDevice:
        # The map is checked where the config is loaded, not first when the cell connects to the coupler.
        from adapters.modbus_io import IOMap, IOMapError

        try:
            IOMap.from_dict(self.map, where="map")
        except IOMapError as exc:
            value = _get_path(self.map, exc.key)
            raise cross_error(exc.key, value, exc.message.removeprefix(f"{value!r}: ")) from None
        return self


def _get_path(data: Any, dotted: str) -> Any:
    """The value at ``map.outputs.x`` style path in ``{"map": data}`` (None where it is absent)."""
    node: Any = {"map": data}
    for key in dotted.split("."):
        node = node.get(key) if isinstance(node, dict) else None
    return node


class DevicesSection(_Section):
    feeder: Annotated[SimDevice | AnyfeedDevice, Field(discriminator="kind")]
    robot: Annotated[SimDevice | VPlusDevice, Field(discriminator="kind")]
    feeder_camera: Annotated[SimDevice | GigEDevice, Field(discriminator="kind")]
    inspection_camera: Annotated[SimDevice | GigEDevice, Field(discriminator="kind")]
    io: Annotated[SimDevice | ModbusDevice, Field(discriminator="kind")]


class SyntheticCalibration(_Section):
    """An ideal downward-looking camera for the simulated cell."""

    px_per_mm: float = Field(gt=0.1, le=100)
    image_size: tuple[int, int] = Field(default=(1024, 768), description="width, height in px")
    origin_px: tuple[float, float] = Field(
        default=(112.0, 96.0), description="pixel of the feeder-plane origin"
    )
    feeder_frame: PoseList


class CalibrationSection(_Section):
    file: str | None = Field(default=None, description="calibration file (cell vision calibrate ...)")
    synthetic: SyntheticCalibration | None = None
    inspection_px_per_mm: float | None = Field(
        default=None,
        gt=1,
        le=500,
        description="scale of the inspection camera at the rig, px/mm; without it teeth are checked in deg/px only",
    )

    @model_validator(mode="after")
    def _one(self) -> CalibrationSection:
        if (self.file is None) == (self.synthetic is None):
            raise cross_error("file", self.file, "give exactly one of 'file' or 'synthetic'")
        return self


class Poses(_Section):
    safe: PoseList
    inspection: PoseList
    pallet_origin: PoseList
    reject_drop: PoseList
    tool_ypr_deg: tuple[float, float, float] = (0.0, 180.0, 0.0)


class Workspace(_Section):
    x_mm: tuple[float, float]
    y_mm: tuple[float, float]
    z_mm: tuple[float, float]

    @model_validator(mode="after")
    def _ordered(self) -> Workspace:
        for name in ("x_mm", "y_mm", "z_mm"):
            lo, hi = getattr(self, name)
            if not lo < hi:
                raise cross_error(name, [lo, hi], "must be [min, max] with min < max")
        return self

    def contains(self, pose: Pose) -> bool:
        return all(
            lo <= v <= hi
            for v, (lo, hi) in zip(
                (pose.x_mm, pose.y_mm, pose.z_mm), (self.x_mm, self.y_mm, self.z_mm), strict=True
            )
        )


class ModelSection(_Section):
    file: str | None = Field(default=None, description="orientation model (cell vision train ... --out)")
    sha256: str | None = Field(
        default=None,
        pattern=r"^[0-9a-f]{64}$",
        description="sha256 of the model file (printed by cell vision train, or sha256sum); a model file is "
        "loaded only when it matches",
    )
    train_synthetic_images: int | None = Field(
        default=None, ge=2, le=200, description="train one at start-up from rendered scenes"
    )
    seed: int = 11

    @model_validator(mode="after")
    def _one(self) -> ModelSection:
        if (self.file is None) == (self.train_synthetic_images is None):
            raise cross_error("file", self.file, "give exactly one of 'file' or 'train_synthetic_images'")
        if self.sha256 is not None and self.file is None:
            raise cross_error("sha256", self.sha256, "pins a model file: give 'file' too")
        return self


class ImagesSection(_Section):
    """Production images kept during a lot (cell.image_ring): reject close-ups and sampled feeder frames."""

    dir: str = Field(min_length=1, description="folder of the image ring (relative to this file's folder)")
    max_mb: float = Field(gt=0, le=1_000_000, description="size of the ring; the oldest images go first")
    feeder_every_n: int = Field(
        default=50, ge=0, le=1_000_000, description="keep every n-th feeder frame (0: none)"
    )


class SimulationSection(_Section):
    """The digital twin behind simulated devices (and behind the wire-level simulators of `cell sim serve`)."""

    hopper_parts: int = Field(default=400, ge=0, le=100_000)
    defect_rate: float = Field(default=0.1, ge=0, le=1)
    seed: int = 1
    time_scale: float = Field(default=0.0, ge=0, le=10, description="1 = real time, 0 = as fast as possible")
    miss_rate: float = Field(default=0.0, ge=0, le=1)
    drop_rate: float = Field(default=0.0, ge=0, le=1)
    operator: bool = Field(
        default=False,
        description="a simulated operator exchanges full pallets, empties the reject bin, refills the hopper "
        "and answers the cell's questions from the twin's truth (off: nobody does, as on a real cell)",
    )
    refill_parts: int = Field(
        default=0,
        ge=0,
        le=100_000,
        description="washers the simulated operator pours into an empty hopper (0: never refills)",
    )
    served_twin: bool = Field(
        default=False,
        description="in-process devices act on a twin served by `cell sim twin` at twin_socket, so the physical "
        "state outlives the cell process (restart and kill tests)",
    )
    twin_socket: str = Field(default="/tmp/washer-cell-twin.sock")
    feeder_port: int = Field(default=4001, ge=1024, le=65535)
    robot_port: int = Field(default=1234, ge=1024, le=65535)
    robot_server: Literal["simulator", "interpreter"] = Field(
        default="simulator",
        description="the wire-level robot: sim_adapters.vplus_sim, or cellserver.V2 itself run by the V+ "
        "interpreter (sim_adapters.vplus_vm)",
    )
    io_port: int = Field(default=5020, ge=1024, le=65535)
    feeder_camera_ip: str = "127.0.0.1"
    inspection_camera_ip: str = "127.0.0.2"


class TraceSection(_Section):
    """Where the cell's trace goes: its own SQLite file (default) or a plant's PostgreSQL server."""

    url: str | None = Field(
        default=None,
        description="trace DB: a SQLite path or postgresql://user@host/db (--db wins; default out/cell.db)",
    )
    spool: str | None = Field(
        default=None, description="local spool of a server's trace (default out/<cell name>-spool.db)"
    )
    behind_alarm_s: float = Field(
        default=5.0, gt=0, le=3600, description="alarm TRACE_BEHIND after the server has been away this long"
    )


class InterlockRowSection(_Section):
    """One row of the interlock table (see ``cell packml table``)."""

    name: str = Field(pattern=r"^[a-z][a-z0-9_]*$", max_length=32)
    input: str = Field(description="the input read: " + ", ".join(il.SOURCES))
    reaction: Literal["hold", "abort"]
    alarm: str = Field(pattern=r"^[A-Z][A-Z0-9_]*$", max_length=32)
    remedy: str = Field(min_length=1, max_length=200)
    blocks: list[str] = Field(
        default_factory=lambda: [c.name.lower() for c in il.MOTION_LEADING_COMMANDS],
        description="operator commands refused while this interlock is open",
    )
    fault_codes: list[str] = Field(default_factory=list, description="device fault codes meaning this")
    implied_by: list[str] = Field(default_factory=list, description="interlocks that explain this one")

    @field_validator("input")
    @classmethod
    def _known_input(cls, v: str) -> str:
        if v not in il.SOURCES:
            raise ValueError(f"unknown input {v!r}; inputs are {', '.join(il.SOURCES)}")
        return v

    @field_validator("blocks")
    @classmethod
    def _commands(cls, v: list[str]) -> list[str]:
        allowed = [c.name.lower() for c in Command]
        for c in v:
            if c not in allowed:
                raise ValueError(f"unknown PackML command {c!r}; commands are {', '.join(allowed)}")
        return v

    def row(self) -> il.InterlockRow:
        return il.InterlockRow(
            self.name,
            self.input,
            il.Reaction(self.reaction),
            self.alarm,
            self.remedy,
            blocks=tuple(Command[b.upper()] for b in self.blocks),
            fault_codes=tuple(self.fault_codes),
            implied_by=tuple(self.implied_by),
        )


def _default_rows() -> list[InterlockRowSection]:
    return [
        InterlockRowSection(
            name=r.name,
            input=r.input,
            reaction=r.reaction.value,
            alarm=r.alarm,
            remedy=r.remedy,
            blocks=[c.name.lower() for c in r.blocks],
            fault_codes=list(r.fault_codes),
            implied_by=list(r.implied_by),
        )
        for r in il.DEFAULT_TABLE
    ]


class InterlocksSection(_Section):
    """Interlock inputs, how often they are polled, and the PackML reaction to each (``rows`` replaces the
    default table as a whole)."""

    poll_period_ms: int = Field(
        default=round(il.DEFAULT_POLL_PERIOD_S * 1000),
        ge=10,
        le=250,
        description="Modbus I/O and robot state poll period; alarms must be raised within 0.5 s",
    )
    rows: list[InterlockRowSection] = Field(default_factory=_default_rows)

    @model_validator(mode="after")
    def _safe_table(self) -> InterlocksSection:
        names = [r.name for r in self.rows]
        for i, name in enumerate(names):
            if name in names[:i]:
                raise cross_error(f"rows.{i}.name", name, "duplicate interlock name")
        for i, r in enumerate(self.rows):
            for other in r.implied_by:
                if other not in names:
                    raise cross_error(f"rows.{i}.implied_by", other, f"no interlock named {other!r}")
        if not any(r.input == "io.estop_ok" and r.reaction == "abort" for r in self.rows):
            raise cross_error("rows", names, "the E-stop chain (io.estop_ok) must have an abort row")
        return self

    def settings(self) -> il.InterlockSettings:
        return il.InterlockSettings(tuple(r.row() for r in self.rows), self.poll_period_ms / 1000.0)


def parse_listen(text: str, default_host: str = "127.0.0.1") -> tuple[str, int]:
    """``"[HOST:]PORT"`` -> (host, port); a bare port binds ``default_host`` (loopback)."""
    host, _, port = str(text).rpartition(":")
    host = host.strip("[]") or default_host
    if not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ValueError(f"{text!r}: expected [HOST:]PORT with PORT 0..65535")
    return host, int(port)


class _Server(_Section):
    """A server section: ``listen`` is [HOST:]PORT, loopback unless an address is named."""

    enabled: bool = False
    listen: str = "127.0.0.1:0"

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str) -> str:
        parse_listen(v)
        return v

    @property
    def host_port(self) -> tuple[str, int]:
        return parse_listen(self.listen)


class UserSection(_Section):
    """Someone who may log in to the HMI or the OPC UA server: ``operator`` commands, ``engineer`` authors and
    approves recipes, ``viewer`` only reads (``cell.auth.RIGHTS``)."""

    name: str = Field(pattern=r"^[A-Za-z0-9_.-]{1,32}$")
    role: Literal[ROLES]
    password_hash: str = Field(
        pattern=r"^scrypt:\d+:\d+:\d+:[0-9a-f]+:[0-9a-f]+$",
        description="scrypt:N:r:p:salt:hash, as printed by `cell hmi hash-password`",
    )


class HmiSection(_Server):
    """The web HMI served by `cell run` (also `cell run --hmi [HOST:]PORT`)."""

    listen: str = "127.0.0.1:8080"
    ideal_cycle_s: float | None = Field(
        default=None,
        gt=0,
        le=600,
        description="the cell's nameplate cycle time, for the live OEE performance",
    )
    session_timeout_s: float = Field(default=8 * 3600, gt=0, le=7 * 24 * 3600)
    allowed_hosts: list[Annotated[str, Field(pattern=r"^[A-Za-z0-9.:\[\]-]{1,253}$")]] = Field(
        default_factory=list,
        description="Host names the HMI answers besides its listen address (and localhost when loopback)",
    )
    max_body_bytes: int = Field(default=16 * 1024, ge=1024, le=1024 * 1024)
    max_requests_per_client: int = Field(default=16, ge=1, le=1000)
    recipes_dir: str | None = Field(
        default=None,
        description="where the Recipes area reads and writes recipe files (default: the shipped recipes/)",
    )
    samples_dir: str | None = Field(
        default=None,
        description="sample images per recipe for the Recipes area's qualification: NAME/feeder/, "
        "NAME/feeder_labels.csv, NAME/closeup/, NAME/closeup_labels.csv",
    )
    max_draft_images: int = Field(
        default=64,
        ge=1,
        le=10_000,
        description="images (feeder and close-up) the Recipes area keeps per recipe",
    )
    max_draft_mib: int = Field(
        default=256, ge=1, le=64 * 1024, description="MiB of images the Recipes area keeps per recipe"
    )


class OrdersSection(_Section):
    """Production orders of a served cell (`cell serve`)."""

    require_approved: bool = Field(
        default=True,
        description="an order names an approved recipe version (cell recipe approve, the Recipes area); "
        "false: every recipe that compiles for the cell, as its file is (simulated cells only)",
    )


class OpcuaSection(_Server):
    """PackTags over OPC UA (OPC 30050), served by `cell run` (also `cell run --opcua [HOST:]PORT`)."""

    listen: str = "127.0.0.1:4840"
    security_policies: list[Literal["Basic256Sha256_SignAndEncrypt", "Basic256Sha256_Sign", "None"]] = Field(
        default_factory=lambda: ["Basic256Sha256_SignAndEncrypt"],
        description="endpoints offered; 'None' (no signing, no encryption) only for a trusted network",
    )
    certificate_dir: str = Field(
        default="out/opcua-pki",
        description="server certificate and key, made self-signed on first start (relative to the working directory)",
    )


class PacktagsModbusSection(_Server):
    """PackTags over Modbus TCP (`cell packtags map`), served by `cell run` (also `--packtags-modbus`)."""

    listen: str = "127.0.0.1:5021"
    device_id: int = Field(default=1, ge=0, le=247)
    writes_enabled: bool = Field(default=False, description="accept the command registers at all")
    allowed_writers: list[str] = Field(
        default_factory=lambda: ["127.0.0.1"], description="client addresses whose writes are accepted"
    )


class PlcOrdersSection(_Section):
    """Production orders from the line PLC (OPC 30050 SetProduct / SetParameter + Start, the Modbus order
    registers; ``cell.packtags.plc_orders``): the PLC names a product by number, the cell runs a recipe."""

    products: dict[
        Annotated[int, Field(ge=1, le=2**31 - 1)], Annotated[str, Field(min_length=1, max_length=64)]
    ] = Field(default_factory=dict, description="ProductID -> recipe name (PackMLProductDataType.ProductID)")


_SPARKPLUG_ID = (
    r"^[^/+#\s]{1,64}$"  # a Sparkplug group, edge node or device id: no '/', '+', '#' (topic parts)
)


class MqttTlsSection(_Section):
    """TLS to the broker: the CA that signed its certificate, and a client certificate where it asks for one."""

    ca_file: str = Field(
        min_length=1, description="CA certificate(s), PEM (relative to the working directory)"
    )
    cert_file: str | None = Field(default=None, description="client certificate, PEM")
    key_file: str | None = Field(default=None, description="the client certificate's key, PEM")

    @model_validator(mode="after")
    def _pair(self) -> MqttTlsSection:
        if (self.cert_file is None) != (self.key_file is None):
            raise cross_error("cert_file", self.cert_file, "give both 'cert_file' and 'key_file', or neither")
        return self


class MqttSection(_Section):
    """Plant telemetry: the cell as an MQTT Sparkplug B edge node (`cell run --mqtt HOST:PORT`; `cell packtags
    map --sparkplug` lists the metrics)."""

    enabled: bool = False
    broker: str = Field(
        default="127.0.0.1:1883", description="the broker's HOST:PORT (a bare port: 127.0.0.1)"
    )
    group_id: str = Field(default="washer-cells", pattern=_SPARKPLUG_ID)
    edge_node_id: str | None = Field(
        default=None, pattern=_SPARKPLUG_ID, description="default: the cell's name"
    )
    device_id: str = Field(default="unit", pattern=_SPARKPLUG_ID, description="the PackML unit's device id")
    client_id: str | None = Field(
        default=None, max_length=64, description="MQTT client id (default: group/node)"
    )
    username: str | None = Field(default=None, min_length=1, max_length=128)
    password_env: str | None = Field(
        default=None,
        pattern=r"^[A-Za-z_][A-Za-z0-9_]*$",
        description="environment variable holding the password (never the password in this file)",
    )
    tls: MqttTlsSection | None = None
    keepalive_s: int = Field(default=30, ge=5, le=3600)
    buffer_messages: int = Field(
        default=10_000,
        ge=10,
        le=1_000_000,
        description="messages kept while the broker is away (store and forward); past it the oldest go",
    )
    behind_alarm_s: float = Field(
        default=5.0, gt=0, le=3600, description="warning MQTT_BEHIND after the broker has been away this long"
    )
    commands_enabled: bool = Field(
        default=False,
        description="accept PackML commands in DCMD (Command/CntrlCmd, Command/UnitMode), through the runner's "
        "queue; needs a broker login (username) so that the broker decides who may publish them",
    )

    @field_validator("broker")
    @classmethod
    def _broker(cls, v: str) -> str:
        parse_listen(v)
        return v

    @model_validator(mode="after")
    def _logins(self) -> MqttSection:
        if self.password_env is not None and self.username is None:
            raise cross_error("password_env", self.password_env, "a password needs 'username' too")
        if (
            self.commands_enabled
            and self.username is None
            and (self.tls is None or self.tls.cert_file is None)
        ):
            raise cross_error(
                "commands_enabled",
                True,
                "commands need a broker login: give 'username' or a TLS client certificate",
            )
        return self

    @property
    def host_port(self) -> tuple[str, int]:
        return parse_listen(self.broker)


class CellConfig(_Section):
    schema_version: Literal[1]
    name: str = Field(min_length=1, max_length=64)
    description: str = ""
    devices: DevicesSection
    calibration: CalibrationSection
    poses: Poses
    workspace: Workspace
    model: ModelSection
    simulation: SimulationSection = Field(default_factory=SimulationSection)
    interlocks: InterlocksSection = Field(default_factory=InterlocksSection)
    hmi: HmiSection = Field(default_factory=HmiSection)
    orders: OrdersSection = Field(default_factory=OrdersSection)
    opcua: OpcuaSection = Field(default_factory=OpcuaSection)
    packtags_modbus: PacktagsModbusSection = Field(default_factory=PacktagsModbusSection)
    mqtt: MqttSection = Field(default_factory=MqttSection)
    plc_orders: PlcOrdersSection = Field(default_factory=PlcOrdersSection)
    users: list[UserSection] = Field(default_factory=list, description="HMI and OPC UA logins")
    trace: TraceSection = Field(default_factory=TraceSection)
    images: ImagesSection | None = None

    @model_validator(mode="after")
    def _poses_inside(self) -> CellConfig:
        for name in ("safe", "inspection", "pallet_origin", "reject_drop"):
            pose = Pose(*getattr(self.poses, name))
            if not self.workspace.contains(pose):
                raise cross_error(
                    f"poses.{name}", list(getattr(self.poses, name)), "lies outside the workspace envelope"
                )
        return self

    @property
    def all_simulated(self) -> bool:
        return all(getattr(self.devices, n).kind == "sim" for n in DevicesSection.model_fields)

    def pose(self, name: str) -> Pose:
        return Pose(*getattr(self.poses, name))


def config_path(path_or_name: str | Path) -> Path:
    """A config's file: a bare name (no suffix, no such file) is ``cells/<name>.yaml``."""
    p = Path(path_or_name)
    return CELLS_DIR / f"{p}.yaml" if not p.suffix and not p.exists() else p


def load_config(path_or_name: str | Path) -> tuple[CellConfig, Path]:
    """Load and validate a cell config; a bare name resolves to ``cells/<name>.yaml``. Returns the model and
    the file's path (relative paths inside are relative to its folder)."""
    p = config_path(path_or_name)
    where = str(p)
    text = read_text_limited(p, MAX_CONFIG_BYTES, ConfigError, "a cell config")
    data = load_yaml_text(text, where, ConfigError)
    if not isinstance(data, dict):
        raise ConfigError(where, f"top level must be a mapping of sections, got {type(data).__name__}")
    try:
        return CellConfig.model_validate(data), p
    except ValidationError as exc:
        raise ConfigError(where, format_validation_error(exc, CellConfig)) from None


def resolve_path(config_path: Path, relative: str) -> Path:
    q = Path(relative)
    return q if q.is_absolute() else (config_path.parent / q).resolve()
