"""Bring-up of one CiA 402 drive: what its EDS/DCF and its vendor profile say it has, written
and read back over SDO, and a report of every value with its source.

Two steps:

* :func:`prepare_drives` (before any bus opens): each drive's EDS/DCF is parsed
  (``canopen.import_od``) and checked against drives.toml and the drive's profile
  (:mod:`cspr_hil.drivers.profiles`): the objects the gateway needs exist, a unit the drive does
  not hold is given in drives.toml, a limit drives.toml sets has an object to go to, the DCF's
  ParameterValues to download are encoded. A refusal is a ``ConfigError`` naming drives.toml,
  the drive and the key (or the EDS/DCF and the object).
* :class:`DriveBringUp` (NMT pre-operational, blocking, SDO only): identity (1000h, 1018h,
  1008h), supported modes, the DCF download (segmented where needed, as canopen's
  ``load_configuration`` does, without its PDO part: the gateway writes its own layout), units
  (read; a value drives.toml gives must agree: the mismatch names every key involved), mode 10,
  heartbeats, 6007h/605Ah, limits (written and read back where drives.toml sets them, else
  read), the cycle time, the brake output and the PDO layout. It returns a :class:`DriveReport`
  and the :class:`ResolvedDrive` the cyclic phase converts with.

Every value of the report says where it came from: ``drive`` (read from its object),
``profile`` (a vendor fact, e.g. 6076h in uN m on an EPOS4, or a rule of the profile applied to
the drive's values) or ``configuration`` (drives.toml, written to the drive and read back, or
used where the drive has no object). Later checks before motion read the report's values.
"""
from __future__ import annotations

import configparser
import functools
import math
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import canopen
from canopen.objectdictionary import ODArray, ODRecord, ODVariable, datatypes

from cspr_hil.clock import Clock
from cspr_hil.config import DriveSettings, DrivesConfig
from cspr_hil.errors import ConfigError, DriveError

from . import cia402 as c
from .profiles import DriveProfile, profile as profile_named
from .sdo import SdoClient
from .units import (SI_VELOCITY_INC_PER_S, SI_VELOCITY_RPM, VELOCITY_UNIT_CODES, DriveUnits, INTEGER16_MAX)

DRIVE, PROFILE, CONFIGURATION = "drive", "profile", "configuration"
_UNIT_NAMES = {v: k for k, v in VELOCITY_UNIT_CODES.items()}
_FMT = {datatypes.BOOLEAN: "B", datatypes.INTEGER8: "b", datatypes.INTEGER16: "h", datatypes.INTEGER32: "i",
        datatypes.UNSIGNED8: "B", datatypes.UNSIGNED16: "H", datatypes.UNSIGNED32: "I"}
_WRITABLE = frozenset({"rw", "wo", "rww", "rwr"})


class DriveConfigMismatch(DriveError):
    """A drive's object does not hold the value the configuration requires.

    ``keys`` are the drives.toml keys involved (e.g. both ``rated_torque`` and
    ``rated_torque_unit``), ``drive`` the drive's name."""

    def __init__(self, node_id: int, index: int, subindex: int, name: str, expected, actual, advice: str,
                 *, drive: str = "", keys: tuple[str, ...] = ()):
        self.node_id, self.index, self.subindex = node_id, index, subindex
        self.expected, self.actual = expected, actual
        self.drive, self.keys = drive, tuple(keys)
        who = f"node {node_id}" + (f" (drive '{drive}')" if drive else "")
        super().__init__(f"{who}: 0x{index:04X}:{subindex:02X} {name} is {_fmt(actual)}, expected "
                         f"{_fmt(expected)}: {advice}")


def _fmt(v) -> str:
    return f"{v} (0x{v & 0xFFFFFFFF:X})" if isinstance(v, int) else str(v)


# ---------------------------------------------------------------------------------------------
# the report
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Value:
    """One value of the bring-up report."""

    name: str
    value: object                  # a number where it is one (checks read it), else text
    unit: str = ""
    source: str = DRIVE            # drive | profile | configuration
    where: str = ""                # the object(s), the drives.toml key, or the profile's rule
    note: str = ""

    def text(self) -> str:
        value = f"{self.value:.7g}" if isinstance(self.value, float) else str(self.value)
        v = f"{value}{' ' + self.unit if self.unit else ''}"
        return f"{self.name}: {v}  [{self.source}: {self.where}]" + (f"  {self.note}" if self.note else "")

    def as_dict(self) -> dict:
        return {"name": self.name, "value": self.value, "unit": self.unit, "source": self.source,
                "where": self.where, "note": self.note}


@dataclass
class DriveReport:
    """What bring-up found and set on one drive (sections of :class:`Value`)."""

    name: str
    node_id: int
    cable: int
    profile: str
    eds: str
    identity: list[Value] = field(default_factory=list)
    units: list[Value] = field(default_factory=list)
    limits: list[Value] = field(default_factory=list)
    heartbeat: list[Value] = field(default_factory=list)
    cycle: list[Value] = field(default_factory=list)
    pdos: list[str] = field(default_factory=list)
    downloads: list[str] = field(default_factory=list)
    complete: bool = False

    SECTIONS = ("identity", "units", "limits", "heartbeat", "cycle")

    def values(self) -> list[Value]:
        return [v for s in self.SECTIONS for v in getattr(self, s)]

    def value(self, name: str) -> Value:
        for v in self.values():
            if v.name == name:
                return v
        raise KeyError(name)

    def lines(self) -> list[str]:
        out = [f"drive '{self.name}' node {self.node_id} (cable {self.cable}): {self.profile} profile, "
               f"{Path(self.eds).name}" + ("" if self.complete else "  -- bring-up did not complete")]
        for s in self.SECTIONS:
            for v in getattr(self, s):
                out.append(f"  {s:<9} {v.text()}")
        for p in self.pdos:
            out.append(f"  pdo       {p}")
        for d in self.downloads:
            out.append(f"  download  {d}")
        return out

    def as_dict(self) -> dict:
        d = {"name": self.name, "node_id": self.node_id, "cable": self.cable, "profile": self.profile,
             "eds": self.eds, "complete": self.complete, "pdos": list(self.pdos), "downloads": list(self.downloads)}
        for s in self.SECTIONS:
            d[s] = [v.as_dict() for v in getattr(self, s)]
        return d


@dataclass(frozen=True)
class LimitOverride:
    """Lower limits for one drive, for one run (the commissioning run's): a drum torque (N m) and
    a drum speed (rad/s), converted with the drive's own units and written (6072h or the vendor's
    current limit, the per mille or mA nearest below; 6080h, the rpm nearest above) where they are
    below what drives.toml or the drive has. The values they replace are kept in
    :attr:`DriveBringUp.restore` (``Cia402CstNetwork.restore_limits`` writes them back).
    ``reason`` names them in the report."""

    torque_Nm: float | None = None
    speed_rad_s: float | None = None
    reason: str = "override"

    def __post_init__(self):
        for k in ("torque_Nm", "speed_rad_s"):
            v = getattr(self, k)
            if v is not None and not (v > 0 and math.isfinite(v)):
                raise ValueError(f"LimitOverride.{k} must be positive and finite, got {v!r}")


@dataclass(frozen=True)
class ResolvedDrive:
    """What the cyclic phase converts and checks with, for one drive."""

    units: DriveUnits
    max_motor_speed_rpm: float      # 6080h (what the drive faults on)
    speed_limit_rpm: float          # the lowest of every motor speed limit the drive reports
    torque_limit_Nm: float          # drum torque at the per mille limit the gateway saturates to
    heartbeat_producer_ms: int


# ---------------------------------------------------------------------------------------------
# the drive's dictionary (EDS/DCF) and the plan, before any bus
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriveObjects:
    """The objects of one drive as its EDS/DCF declares them (``canopen.import_od``)."""

    path: str
    variables: dict
    indices: frozenset
    file_node_id: int | None          # [DeviceComissioning] NodeID of a DCF
    has_parameter_values: bool

    def has(self, index: int, subindex: int = 0) -> bool:
        return (index, subindex) in self.variables

    def var(self, index: int, subindex: int = 0) -> ODVariable:
        return self.variables[(index, subindex)]

    def fmt(self, index: int, subindex: int = 0) -> str | None:
        """struct code of an integer object of at most 4 bytes (None: larger or not an integer)."""
        return _FMT.get(self.var(index, subindex).data_type)

    def name(self, index: int, subindex: int = 0) -> str:
        v = self.variables.get((index, subindex))
        return v.name if v is not None else f"{index:04X}h:{subindex:02X}"

    def declared(self, index: int, subindex: int = 0):
        """The value the file declares (ParameterValue, else DefaultValue, else None)."""
        v = self.variables.get((index, subindex))
        if v is None:
            return None
        return v.value if v.value is not None else v.default


def load_objects(path: str | Path, node_id: int) -> DriveObjects:
    """The objects of the EDS/DCF at ``path`` for ``node_id`` (parsed once per file version:
    a DCF takes ~0.1 s, and the gateway and the emulator both read it)."""
    path = Path(path)
    try:
        st = path.stat()
    except OSError as e:
        raise ConfigError(str(path), "", f"cannot read the drive's EDS/DCF: {e}") from None
    return _load_objects(str(path.resolve()), node_id, st.st_mtime_ns, st.st_size)


@functools.lru_cache(maxsize=32)
def _load_objects(path_str: str, node_id: int, mtime_ns: int, size: int) -> DriveObjects:
    """(``mtime_ns`` and ``size`` key the cache: an edited file is read again.) The result is
    shared: nothing may change it."""
    path = Path(path_str)
    check_eds_text(path)
    try:
        od = canopen.import_od(str(path), node_id)
    except Exception as e:  # noqa: BLE001 - canopen's parser raises ValueError, KeyError, TypeError ... on bad files
        raise ConfigError(str(path), "", f"cannot parse the drive's EDS/DCF ({type(e).__name__}: {e})") from None
    variables = {}
    for obj in od.values():
        members = [obj] if isinstance(obj, ODVariable) else list(obj.values()) if isinstance(obj, (ODRecord, ODArray)) else []
        for var in members:
            variables[(var.index, var.subindex)] = var
    file_node = None
    raw = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    raw.optionxform = str
    try:
        raw.read(str(path), encoding="latin-1")
        if raw.has_option("DeviceComissioning", "NodeID"):
            file_node = int(raw.get("DeviceComissioning", "NodeID"), 0)
    except (configparser.Error, ValueError):
        file_node = None
    return DriveObjects(str(path), variables, frozenset(i for i, _ in variables), file_node,
                        any(v.value is not None for v in variables.values()))


_EDS_OBJECT = re.compile(r"^([0-9A-Fa-f]{4})(sub([0-9A-Fa-f]{1,2}))?$")
_EDS_INTEGER_TYPES = frozenset({0x1, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7, 0x10, 0x12, 0x13, 0x14, 0x15, 0x16, 0x18, 0x19, 0x1A,
                                0x1B})
_EDS_FLOAT_TYPES = frozenset({0x8, 0x11})
_EDS_BYTES_TYPES = frozenset({0x9, 0xA, 0xB, 0xC, 0xD, 0xF})
_EDS_ACCESS = frozenset({"ro", "wo", "rw", "rwr", "rww", "const"})


def check_eds_text(path: Path) -> None:
    """The EDS/DCF is an INI file whose object sections hold well-formed fields: refused
    (ConfigError naming the file, the line, the section and the field) where it is not text,
    not INI, or an object's ObjectType, DataType, AccessType, LowLimit, HighLimit, DefaultValue
    or ParameterValue does not parse (canopen's own parser would fail without saying where, or
    take the value for a string)."""
    where = str(path)
    try:
        data = path.read_bytes()
    except OSError as e:
        raise ConfigError(where, "", f"cannot read the drive's EDS/DCF: {e}") from None
    if b"\0" in data:
        line = data[:data.index(b"\0")].count(b"\n") + 1
        raise ConfigError(where, f"line {line}", "a NUL byte: this is not an EDS/DCF (a text file of [sections])")
    text = data.decode("latin-1")
    lines = text.splitlines()

    def line_of(section: str, key: str | None = None) -> int:
        inside = False
        for i, ln in enumerate(lines, 1):
            t = ln.strip()
            if t.startswith("["):
                if inside and key is not None:
                    break
                inside = t.lower() == f"[{section.lower()}]"
                if inside and key is None:
                    return i
            elif inside and key is not None and t.split("=")[0].strip().lower() == key.lower():
                return i
        return 0

    raw = configparser.RawConfigParser(inline_comment_prefixes=(";",), strict=True, interpolation=None)
    raw.optionxform = str
    try:
        raw.read_string(text, source=where)
    except configparser.Error as e:
        line = getattr(e, "lineno", None) or (e.errors[0][0] if getattr(e, "errors", None) else None)
        msg = str(e).splitlines()[0]
        raise ConfigError(where, f"line {line}" if line else "", f"not an EDS/DCF (an INI file of [sections]): "
                          f"{msg}") from None
    objects = [sec for sec in raw.sections() if _EDS_OBJECT.match(sec)]
    if not objects:
        raise ConfigError(where, "", "holds no object section ([1000], [6077], ...): not an EDS/DCF")

    def fail(sec, key, message):
        return ConfigError(where, f"line {line_of(sec, key)}: [{sec}] {key}", message)

    for sec in objects:
        fields = raw[sec]

        def number(key, as_float=False):
            v = fields.get(key)
            if v is None or not v.strip():
                return None
            t = re.sub(r"\$NODEID\s*\+?", "", v.strip(), flags=re.IGNORECASE).strip()
            if not t:
                return 0
            try:
                return float(t) if as_float else int(t, 0)
            except ValueError:
                raise fail(sec, key, f"{v.strip()!r} is not {'a number' if as_float else 'an integer'}") from None

        otype = number("ObjectType")
        if otype is not None and otype not in (0x2, 0x5, 0x6, 0x7, 0x8, 0x9):
            raise fail(sec, "ObjectType", f"0x{otype:X} is no CiA 306 object type (7 VAR, 8 ARRAY, 9 RECORD)")
        if otype in (0x8, 0x9):
            continue                                   # the members are their own sections
        dtype = number("DataType")
        if dtype is None:
            if otype in (None, 0x7) and fields.get("CompactSubObj") is None:
                raise fail(sec, "DataType", "missing: a VAR object needs its data type")
            continue
        if dtype not in _EDS_INTEGER_TYPES | _EDS_FLOAT_TYPES | _EDS_BYTES_TYPES:
            raise fail(sec, "DataType", f"0x{dtype:04X} is no CiA 301 data type")
        access = fields.get("AccessType")
        if access is not None and access.strip().lower() not in _EDS_ACCESS:
            raise fail(sec, "AccessType", f"{access.strip()!r} is not one of {', '.join(sorted(_EDS_ACCESS))}")
        if dtype in _EDS_BYTES_TYPES:
            continue
        for key in ("LowLimit", "HighLimit", "DefaultValue", "ParameterValue"):
            number(key, as_float=dtype in _EDS_FLOAT_TYPES)


@dataclass(frozen=True)
class Download:
    """One DCF ParameterValue to download."""

    index: int
    subindex: int
    name: str
    data: bytes
    value: object


@dataclass(frozen=True)
class DrivePlan:
    """One drive, checked before any bus: settings, profile, objects, the DCF download."""

    settings: DriveSettings
    profile: DriveProfile
    objects: DriveObjects
    cable: int
    file: str                          # drives.toml
    downloads: tuple[Download, ...] = ()
    skipped: tuple[tuple[str, int], ...] = ()   # (reason, how many objects)

    @property
    def node_id(self) -> int:
        return self.settings.node_id

    def refuse(self, key: str, message: str) -> ConfigError:
        s = self.settings
        return ConfigError(self.file, s.where(key), f"drive '{s.name}' (node {s.node_id}, {self.profile.name} profile, "
                           f"{Path(self.objects.path).name}): {message}")


# objects the gateway needs on every drive, beyond the PDO layout's (checked in prepare)
_REQUIRED = ((c.OD_DEVICE_TYPE, 0), (c.OD_CONTROLWORD, 0), (c.OD_STATUSWORD, 0), (c.OD_MODES_OF_OPERATION, 0),
             (c.OD_MODES_OF_OPERATION_DISPLAY, 0), (c.OD_POSITION_ACTUAL, 0), (c.OD_TARGET_TORQUE, 0),
             (c.OD_TORQUE_ACTUAL, 0), (c.OD_MOTOR_RATED_TORQUE, 0), (c.OD_PRODUCER_HEARTBEAT, 0),
             (c.OD_CONSUMER_HEARTBEAT, 1), (c.OD_DIGITAL_OUTPUTS, 1))
_WHY = {c.OD_PRODUCER_HEARTBEAT: "the gateway watches every drive's heartbeat",
        c.OD_CONSUMER_HEARTBEAT: "the drive must watch the gateway's heartbeat (its reaction when the gateway dies)",
        c.OD_DIGITAL_OUTPUTS: "the brake command (bit 0)",
        c.OD_MOTOR_RATED_TORQUE: "torques are per mille of it"}
# objects the gateway itself writes: a DCF download skips them
_GATEWAY_WRITES = frozenset({c.OD_MODES_OF_OPERATION, c.OD_PRODUCER_HEARTBEAT, c.OD_CONSUMER_HEARTBEAT,
                             c.OD_ABORT_CONNECTION, c.OD_QUICK_STOP_OPTION, c.OD_MAX_TORQUE, c.OD_MAX_MOTOR_SPEED,
                             c.OD_TORQUE_SLOPE, c.OD_POLARITY, c.OD_INTERPOLATION_TIME_PERIOD, c.OD_COMM_CYCLE_PERIOD})


def prepare_drives(cfg: DrivesConfig, layout) -> tuple[DrivePlan, ...]:
    """Check every drive's settings against its EDS/DCF and profile (no bus). ``layout`` is the
    PDO layout (:func:`cspr_hil.drivers.canopen_cst.pdo_layout`)."""
    return tuple(prepare_drive(d, i + 1, cfg.file, layout) for i, d in enumerate(cfg.nodes))


def prepare_drive(s: DriveSettings, cable: int, file: str, layout) -> DrivePlan:
    prof = profile_named(s.profile)
    objects = load_objects(s.eds, s.node_id)
    plan = DrivePlan(s, prof, objects, cable, file)
    has = objects.has

    def need(index, sub, why):
        if not has(index, sub):
            raise plan.refuse("eds", f"the file has no {index:04X}h:{sub:02X} ({why}): check that it is this drive's "
                              f"EDS/DCF")

    for index, sub in _REQUIRED:
        need(index, sub, _WHY.get(index, "the gateway's CST cycle uses it"))
    for p in layout:
        if not p.entries:
            continue
        for sub in (1, 2):
            need(p.comm_index, sub, f"{p.name} communication parameter")
        for k, (index, sub, bits) in enumerate(p.entries, start=1):
            need(p.map_index, k, f"{p.name} mapping entry {k}")
            need(index, sub, f"mapped into {p.name}")
            v = objects.var(index, sub)
            if not v.pdo_mappable:
                raise plan.refuse("eds", f"{index:04X}h:{sub:02X} ({v.name}) is not PDO-mappable in the file, but "
                                  f"the gateway maps it into {p.name}")
    # units the drive does not hold must come from drives.toml
    units = (("encoder_increments_per_rev", prof.encoder_increments, "encoder resolution"),
             ("gear_ratio", prof.gear_motor, "gear ratio"))
    for key, obj, what in units:
        if not has(*obj.key) and not s.given(key):
            raise plan.refuse(key, f"the drive has no {obj} ({obj.name}), where the {prof.name} profile reads the "
                              f"{what}: set {key} for this drive")
    if not has(c.OD_SI_UNIT_VELOCITY) and prof.default_velocity_unit is None and not s.given("velocity_unit"):
        raise plan.refuse("velocity_unit", "the drive has no 60A9h (SI unit velocity) and the profile assumes none: "
                          "set velocity_unit ('inc/s' or 'rpm') for this drive")
    # limits drives.toml sets need an object to go to
    if s.given("torque_slope_permille_per_s") and (prof.torque_slope is None or not has(*prof.torque_slope.key)):
        raise plan.refuse("torque_slope_permille_per_s", "the drive has no torque slope object (6087h): it applies "
                          "the target torque at once; remove the key for this drive")
    if s.given("polarity_object") and (prof.polarity is None or not has(*prof.polarity.key)):
        raise plan.refuse("polarity_object", "the drive has no 607Eh (polarity); remove the key and use polarity = "
                          "'inverted' if it is mounted the other way round (the gateway applies it)")
    if prof.max_torque is not None:
        if not has(*prof.max_torque.key):
            raise plan.refuse("max_torque_permille" if s.given("max_torque_permille") else "eds",
                              f"the drive has no {prof.max_torque} ({prof.max_torque.name}): the gateway needs its "
                              f"torque limit")
    else:
        for o in (prof.current_limit, prof.torque_constant):
            if not has(*o.key):
                raise plan.refuse("eds", f"the file has no {o} ({o.name}), where the {prof.name} profile takes the "
                                  f"torque limit from")
    if not has(c.OD_MAX_MOTOR_SPEED) and not s.given("max_motor_speed_rpm"):
        raise plan.refuse("max_motor_speed_rpm", "the drive has no 6080h (max motor speed): set max_motor_speed_rpm "
                          "for this drive (the gateway checks the speeds it reads against it)")
    if s.download_parameters:
        plan = _plan_download(plan)
    return plan


def _plan_download(plan: DrivePlan) -> DrivePlan:
    s, prof, o = plan.settings, plan.profile, plan.objects
    if not o.has_parameter_values:
        raise plan.refuse("download_parameters", "the file holds no ParameterValue (an EDS, not a DCF): point eds at "
                          "the drive's DCF or set download_parameters = false")
    if o.file_node_id is not None and o.file_node_id != s.node_id and not prof.node_id_objects:
        raise plan.refuse("download_parameters", f"the DCF was made for node {o.file_node_id} and the {prof.name} "
                          f"profile does not know where this vendor keeps node id and bit rate: download a DCF made "
                          f"for node {s.node_id}, or set download_parameters = false")
    downloads, skipped = [], {}
    for (index, sub), var in sorted(o.variables.items()):
        if var.value is None or var.access_type not in _WRITABLE:
            continue
        reason = prof.excluded(index) or ("written by the gateway itself" if index in _GATEWAY_WRITES else None)
        if reason is not None:
            skipped[reason] = skipped.get(reason, 0) + 1
            continue
        try:
            data = var.encode_raw(var.value)
        except (struct.error, ValueError, TypeError, AttributeError) as e:
            raise ConfigError(o.path, f"{index:04X}sub{sub:X}", f"ParameterValue {var.value!r} does not encode as the "
                              f"object's data type 0x{var.data_type:04X}: {e}") from None
        downloads.append(Download(index, sub, var.name, bytes(data), var.value))
    return DrivePlan(s, prof, o, plan.cable, plan.file, tuple(downloads), tuple(sorted(skipped.items())))


# ---------------------------------------------------------------------------------------------
# bring-up over SDO
# ---------------------------------------------------------------------------------------------
class DriveBringUp:
    """Configure one drive in NMT pre-operational (see the module docstring)."""

    def __init__(self, sdo: SdoClient, plan: DrivePlan, *, gateway_node_id: int, period_s: float,
                 interpolation: tuple[int, int], layout, clock: Clock, mode_timeout_s: float,
                 override: LimitOverride | None = None):
        self.sdo, self.plan, self.s, self.p, self.o = sdo, plan, plan.settings, plan.profile, plan.objects
        self.override = override
        self.restore: list[tuple[int, int, int, str]] = []     # (index, sub, value, name) an override replaced
        self.n = plan.node_id
        self.gateway_node_id = gateway_node_id
        self.period_s = period_s
        self.interpolation = interpolation
        self.layout = layout
        self.clock = clock
        self.mode_timeout_s = mode_timeout_s
        s = plan.settings
        self.report = DriveReport(s.name, s.node_id, plan.cable, plan.profile.name, plan.objects.path)

    # -- SDO helpers -------------------------------------------------------------------------
    def read(self, index: int, sub: int = 0, fmt: str | None = None) -> int:
        return self.sdo.read(self.n, index, sub, fmt or self.o.fmt(index, sub) or "I", self.o.name(index, sub))

    def write_verify(self, index: int, sub: int, value: int, name: str = "", mask: int = -1, advice: str = "") -> int:
        fmt = self.o.fmt(index, sub) or "I"
        name = name or self.o.name(index, sub)
        self.sdo.write(self.n, index, sub, fmt, value, name)
        got = self.sdo.read(self.n, index, sub, fmt, name)
        if got & mask != value & mask:
            raise self.mismatch(index, sub, name + " (read back)", value, got, advice or
                                "the drive did not keep the written value (clamped or refused): check its limits in "
                                "the EDS/manual and drives.toml")
        return got

    def mismatch(self, index, sub, name, expected, actual, advice, keys=()):
        return DriveConfigMismatch(self.n, index, sub, name, expected, actual, advice, drive=self.s.name, keys=keys)

    def key(self, k: str) -> str:
        return f"drives.toml {self.s.where(k)}"

    # -- the sequence ------------------------------------------------------------------------
    def run(self) -> tuple[DriveReport, ResolvedDrive]:
        try:
            self._identity()
            self._download()
            units = self._units()
            self._mode()
            self._heartbeat()
            resolved = self._limits(units)
            self._cycle_and_outputs()
            self._pdos()
        except DriveError as e:
            e.report = self.report   # the partial report travels with the refusal
            raise
        self.report.complete = True
        return self.report, resolved

    def _identity(self) -> None:
        rep, o, n = self.report.identity, self.o, self.n
        dt = self.read(c.OD_DEVICE_TYPE, 0, "I")
        if dt != c.DEVICE_TYPE_CIA402_SERVO:
            raise self.mismatch(c.OD_DEVICE_TYPE, 0, "device type", c.DEVICE_TYPE_CIA402_SERVO, dt,
                                "it is not a CiA 402 servo drive: check the node id")
        rep.append(Value("device type", f"0x{dt:08X}", "", DRIVE, "1000h", "CiA 402 servo drive"))
        for sub, what in ((1, "vendor id"), (2, "product code"), (3, "revision number"), (4, "serial number")):
            if not o.has(0x1018, sub):
                continue
            v = self.read(0x1018, sub, "I")
            declared = o.declared(0x1018, sub)
            if sub in (1, 2) and isinstance(declared, int) and declared and declared != v:
                raise self.mismatch(0x1018, sub, what, declared, v,
                                    f"the drive is not the one {Path(o.path).name} describes ({self.key('eds')}): "
                                    f"check the node id, or give this drive its own EDS/DCF")
            rep.append(Value(what, f"0x{v:08X}", "", DRIVE, f"1018h:{sub:02X}"))
        if o.has(0x1008):
            raw = self.sdo.upload_segmented(n, 0x1008, 0, "manufacturer device name")
            rep.append(Value("device name", raw.rstrip(b"\0").decode("latin-1"), "", DRIVE, "1008h"))
        if o.has(c.OD_SUPPORTED_DRIVE_MODES):
            modes = self.read(c.OD_SUPPORTED_DRIVE_MODES, 0, "I")
            if not modes & c.SUPPORTED_MODE_CST_BIT:
                raise self.mismatch(c.OD_SUPPORTED_DRIVE_MODES, 0, "supported drive modes", "bit 0x200 (CST)",
                                    f"0x{modes:08X}", "the drive does not support cyclic synchronous torque mode; "
                                    "this gateway needs it")
            rep.append(Value("supported modes", f"0x{modes:08X}", "", DRIVE, "6502h", "CST (bit 9) supported"))

    def _download(self) -> None:
        plan = self.plan
        if not self.s.download_parameters:
            return
        segmented = 0
        for d in plan.downloads:
            if len(d.data) <= 4:
                self.sdo.download(self.n, d.index, d.subindex, d.data, d.name)
            else:
                self.sdo.download_segmented(self.n, d.index, d.subindex, d.data, d.name)
                segmented += 1
        self.report.downloads.append(f"{len(plan.downloads)} ParameterValues of {Path(self.o.path).name} written"
                                     f" ({segmented} segmented) [{self.key('download_parameters')}]")
        for reason, count in plan.skipped:
            self.report.downloads.append(f"{count} skipped: {reason}")

    def _units(self) -> DriveUnits:
        s, p, o, rep = self.s, self.p, self.o, self.report.units
        # rated torque (6076h, in the profile's unit)
        rated = self.read(c.OD_MOTOR_RATED_TORQUE)
        unit_Nm = p.rated_torque_unit_Nm
        drive_uNm = rated * (1000 if p.rated_torque_unit == "mNm" else 1)
        if rated == 0:
            raise self.mismatch(c.OD_MOTOR_RATED_TORQUE, 0, "motor rated torque", "> 0", 0,
                                "the drive holds no motor data: commission the motor (the vendor's tool) or download "
                                "its DCF (download_parameters = true)")
        if s.given("rated_torque"):
            cfg_unit = s.rated_torque_unit or p.rated_torque_unit
            cfg_uNm = s.rated_torque * (1000 if cfg_unit == "mNm" else 1)
            if cfg_uNm != drive_uNm:
                k1, k2 = self.key("rated_torque"), self.key("rated_torque_unit")
                unit_src = f"{k2} = '{cfg_unit}'" if s.rated_torque_unit else f"no rated_torque_unit: the profile's '{cfg_unit}'"
                raise self.mismatch(
                    c.OD_MOTOR_RATED_TORQUE, 0, "motor rated torque",
                    f"{s.rated_torque} {cfg_unit} = {cfg_uNm * 1e-6:g} N m ({k1} = {s.rated_torque}, {unit_src})",
                    f"{rated} {p.rated_torque_unit} = {drive_uNm * 1e-6:g} N m (the {p.name} profile reads 6076h in "
                    f"{p.rated_torque_unit})",
                    f"set rated_torque = {rated} and rated_torque_unit = '{p.rated_torque_unit}' for drive "
                    f"'{s.name}' (or remove both to take the drive's value)",
                    keys=(s.where("rated_torque"), s.where("rated_torque_unit")))
            src, where = DRIVE, f"6076h = {self.key('rated_torque')}"
        else:
            src, where = DRIVE, "6076h"
        rep.append(Value("rated torque", rated * unit_Nm, "N m (motor)", src, where,
                         f"6076h = {rated}, in {p.rated_torque_unit} by the {p.name} profile"))
        # encoder resolution
        inc_obj, rev_obj = p.encoder_increments, p.encoder_revolutions
        if o.has(*inc_obj.key):
            inc = self.read(*inc_obj.key)
            revs = self.read(*rev_obj.key) if rev_obj is not None and o.has(*rev_obj.key) else 1
            objs = f"{inc_obj}" + (f"/{rev_obj.subindex:02X}" if rev_obj is not None and o.has(*rev_obj.key) else "")
            if revs == 0 or inc == 0:
                raise self.mismatch(inc_obj.index, inc_obj.subindex, inc_obj.name, "> 0", f"{inc} / {revs}",
                                    "the drive reports no encoder resolution: check its sensor configuration")
            if s.given("encoder_increments_per_rev") and inc != s.encoder_increments_per_rev * revs:
                raise self.mismatch(
                    inc_obj.index, inc_obj.subindex, inc_obj.name,
                    f"{s.encoder_increments_per_rev} increments / 1 rev ({self.key('encoder_increments_per_rev')})",
                    f"{inc} / {revs}", f"set encoder_increments_per_rev = {inc / revs:g} for drive '{s.name}' (the "
                    f"drive's {objs}), or remove it to take the drive's value",
                    keys=(s.where("encoder_increments_per_rev"),))
            increments, src, where = inc / revs, DRIVE, objs + (f" = {self.key('encoder_increments_per_rev')}"
                                                                if s.given("encoder_increments_per_rev") else "")
        else:
            increments, src, where = float(s.encoder_increments_per_rev), CONFIGURATION, self.key("encoder_increments_per_rev")
            where += f" (the drive has no {inc_obj}: not checked)"
        rep.append(Value("encoder resolution", increments, "increments per motor rev", src, where))
        # gear
        gm, gs = p.gear_motor, p.gear_shaft
        if o.has(*gm.key):
            motor, shaft = self.read(*gm.key), self.read(*gs.key) if o.has(*gs.key) else 1
            objs = f"{gm}/{gs.subindex:02X}"
            if shaft == 0 or motor == 0:
                raise self.mismatch(gm.index, gm.subindex, "gear ratio", "> 0", f"{motor} / {shaft}",
                                    "the drive holds no gear ratio")
            gear = motor / shaft
            if s.given("gear_ratio") and abs(gear - s.gear_ratio) > 1e-9 * s.gear_ratio:
                raise self.mismatch(gm.index, gm.subindex, "gear ratio",
                                    f"{s.gear_ratio} motor revs per drum rev ({self.key('gear_ratio')})",
                                    f"{motor} / {shaft} = {gear:g}",
                                    f"set gear_ratio = {gear:g} for drive '{s.name}' (the drive's {objs}), or remove "
                                    f"it to take the drive's value", keys=(s.where("gear_ratio"),))
            src, where = DRIVE, objs + (f" = {self.key('gear_ratio')}" if s.given("gear_ratio") else "")
            gear_motor, gear_shaft = motor, shaft
        else:
            gear = s.gear_ratio
            src, where = CONFIGURATION, self.key("gear_ratio") + f" (the drive has no {gm}: not checked)"
            gear_motor, gear_shaft = gear, 1
        rep.append(Value("gear ratio", float(gear), "motor revs per drum rev", src, where))
        # velocity unit
        if o.has(c.OD_SI_UNIT_VELOCITY):
            code = self.read(c.OD_SI_UNIT_VELOCITY)
            if code not in _UNIT_NAMES:
                raise self.mismatch(c.OD_SI_UNIT_VELOCITY, 0, "SI unit velocity", "inc/s or rpm",
                                    f"0x{code:08X}", f"the gateway reads velocities in 0x{SI_VELOCITY_INC_PER_S:08X} "
                                    f"(inc/s) or 0x{SI_VELOCITY_RPM:08X} (rpm): set the drive's 60A9h to one of them "
                                    f"(or velocity_source = 'position-difference')")
            if s.given("velocity_unit") and VELOCITY_UNIT_CODES[s.velocity_unit] != code:
                raise self.mismatch(c.OD_SI_UNIT_VELOCITY, 0, "SI unit velocity",
                                    f"{s.velocity_unit} ({self.key('velocity_unit')})", f"0x{code:08X} ({_UNIT_NAMES[code]})",
                                    f"set velocity_unit = '{_UNIT_NAMES[code]}' for drive '{s.name}' (0x"
                                    f"{SI_VELOCITY_INC_PER_S:08X} = inc/s, 0x{SI_VELOCITY_RPM:08X} = rpm), or remove "
                                    f"it to take the drive's value", keys=(s.where("velocity_unit"),))
            unit, src, where = _UNIT_NAMES[code], DRIVE, "60A9h"
        elif s.given("velocity_unit"):
            unit, src, where = s.velocity_unit, CONFIGURATION, self.key("velocity_unit") + " (the drive has no 60A9h)"
        else:
            unit, src, where = p.default_velocity_unit, PROFILE, f"{p.name} profile (the drive has no 60A9h)"
        rep.append(Value("velocity unit", unit, "", src, where))
        rep.append(Value("polarity", s.polarity, "", CONFIGURATION,
                         self.key("polarity") if "polarity" in dict(s.origin) else "default",
                         "applied by the gateway (the sign of counts, speeds and torques)"))
        return DriveUnits(increments_per_motor_rev=increments, gear_ratio=gear_motor / gear_shaft,
                          velocity_unit=VELOCITY_UNIT_CODES[unit], rated_torque_Nm=rated * unit_Nm, sign=s.sign)

    def _mode(self) -> None:
        self.write_verify(c.OD_MODES_OF_OPERATION, 0, c.MODE_CST, "modes of operation")
        deadline = self.clock.now() + self.mode_timeout_s
        while True:
            mode = self.read(c.OD_MODES_OF_OPERATION_DISPLAY, 0, "b")
            if mode == c.MODE_CST:
                return
            if self.clock.now() >= deadline:
                raise self.mismatch(c.OD_MODES_OF_OPERATION_DISPLAY, 0, "modes of operation display", c.MODE_CST,
                                    mode, "the drive did not switch to cyclic synchronous torque mode after 6060h = 10")

    def _heartbeat(self) -> None:
        s, o, rep = self.s, self.o, self.report.heartbeat
        self.write_verify(c.OD_PRODUCER_HEARTBEAT, 0, s.heartbeat_producer_ms, "producer heartbeat time")
        rep.append(Value("producer heartbeat", s.heartbeat_producer_ms, "ms", CONFIGURATION,
                         f"{self.key('heartbeat_producer_ms')} -> 1017h"))
        self.write_verify(c.OD_CONSUMER_HEARTBEAT, 1, self.gateway_node_id << 16 | s.heartbeat_consumer_ms,
                          "consumer heartbeat time")
        rep.append(Value("consumer heartbeat", s.heartbeat_consumer_ms, "ms", CONFIGURATION,
                         f"{self.key('heartbeat_consumer_ms')} -> 1016h:01", f"watching node {self.gateway_node_id}"))
        for index, key, what in ((c.OD_ABORT_CONNECTION, "abort_connection_option", "abort connection option"),
                                 (c.OD_QUICK_STOP_OPTION, "quick_stop_option", "quick stop option")):
            if o.has(index):
                value = getattr(s, key)
                self.write_verify(index, 0, value, what)
                rep.append(Value(what, value, "", CONFIGURATION, f"{self.key(key)} -> {index:04X}h"))
            else:
                rep.append(Value(what, "the drive's own", "", DRIVE, f"no {index:04X}h"))

    def _limits(self, units: DriveUnits) -> ResolvedDrive:
        s, p, o, rep = self.s, self.p, self.o, self.report.limits
        rated_Nm = units.rated_torque_Nm
        ov = self.override if self.override is not None else LimitOverride()
        # the override's drum torque as per mille of 6076h (the nearest below)
        ov_pm = None if ov.torque_Nm is None else ov.torque_Nm / (rated_Nm * units.gear_ratio) * 1000.0
        # torque limit, per mille of 6076h
        if p.max_torque is not None:
            obj = p.max_torque
            if s.given("max_torque_permille"):
                permille = self.write_verify(*obj.key, s.max_torque_permille, "max torque")
                src, where = CONFIGURATION, f"{self.key('max_torque_permille')} -> {obj}"
            else:
                permille = self.read(*obj.key)
                src, where = DRIVE, f"{obj}"
            if ov_pm is not None and math.floor(ov_pm + 1e-9) < permille:
                self.restore.append((*obj.key, permille, "max torque"))
                permille = self.write_verify(*obj.key, max(1, math.floor(ov_pm + 1e-9)), "max torque")
                src, where = CONFIGURATION, f"{ov.reason}: {ov.torque_Nm:.4g} N m at the drum -> {obj} (restored after)"
            limit = float(permille)
        else:
            kt_obj, i_obj = p.torque_constant, p.current_limit
            kt = self.read(*kt_obj.key)
            if kt == 0:
                raise self.mismatch(kt_obj.index, kt_obj.subindex, kt_obj.name, "> 0 uN m/A", 0,
                                    "the drive holds no motor data: commission the motor or download its DCF "
                                    f"(download_parameters = true): the {p.name} profile computes the torque limit "
                                    f"from it")
            rated_uNm = rated_Nm * 1e6
            if s.given("max_torque_permille"):
                mA = math.floor(s.max_torque_permille * rated_uNm / kt + 1e-9)
                mA = self.write_verify(*i_obj.key, mA, i_obj.name)
                src, where = CONFIGURATION, (f"{self.key('max_torque_permille')} -> {i_obj} = {mA} mA (x {kt_obj} "
                                             f"= {kt} uN m/A, {p.name} profile)")
            else:
                mA = self.read(*i_obj.key)
                src, where = PROFILE, f"{i_obj} = {mA} mA x {kt_obj} = {kt} uN m/A ({p.name} profile)"
            if ov_pm is not None and math.floor(ov_pm * rated_uNm / kt + 1e-9) < mA:
                self.restore.append((*i_obj.key, mA, i_obj.name))
                mA = self.write_verify(*i_obj.key, max(1, math.floor(ov_pm * rated_uNm / kt + 1e-9)), i_obj.name)
                src, where = CONFIGURATION, (f"{ov.reason}: {ov.torque_Nm:.4g} N m at the drum -> {i_obj} = {mA} mA "
                                             f"(x {kt_obj} = {kt} uN m/A, {p.name} profile; restored after)")
            limit = mA * kt / rated_uNm
        tt = o.var(c.OD_TARGET_TORQUE)
        top = INTEGER16_MAX
        note = ""
        if tt.max is not None and tt.max < top:
            top = int(tt.max)
            note = f"; 6071h accepts at most {top} (EDS HighLimit)"
        max_pm = max(0, min(math.floor(limit + 1e-9), top))
        rep.append(Value("max torque", limit, "per mille of the rated torque", src, where,
                         f"the gateway saturates to +-{max_pm} per mille = {max_pm * rated_Nm * units.gear_ratio / 1000:.4g} "
                         f"N m at the drum{note}"))
        # motor speed
        ov_rpm = None if ov.speed_rad_s is None else max(1, math.ceil(units.motor_rpm(ov.speed_rad_s) * units.sign - 1e-9))
        if o.has(c.OD_MAX_MOTOR_SPEED):
            if s.given("max_motor_speed_rpm"):
                speed = self.write_verify(c.OD_MAX_MOTOR_SPEED, 0, s.max_motor_speed_rpm, "max motor speed")
                src, where = CONFIGURATION, f"{self.key('max_motor_speed_rpm')} -> 6080h"
            else:
                speed, src, where = self.read(c.OD_MAX_MOTOR_SPEED), DRIVE, "6080h"
        else:
            speed, src, where = s.max_motor_speed_rpm, CONFIGURATION, self.key("max_motor_speed_rpm") + " (no 6080h)"
        if ov_rpm is not None and ov_rpm < speed:
            if o.has(c.OD_MAX_MOTOR_SPEED):
                self.restore.append((c.OD_MAX_MOTOR_SPEED, 0, speed, "max motor speed"))
                speed = self.write_verify(c.OD_MAX_MOTOR_SPEED, 0, ov_rpm, "max motor speed")
                src, where = CONFIGURATION, f"{ov.reason} -> 6080h (restored after)"
            else:
                speed, src, where = ov_rpm, CONFIGURATION, f"{ov.reason} (no 6080h: the gateway checks it)"
        rep.append(Value("max motor speed", speed, "rpm", src, where))
        lowest = float(speed)
        for obj in p.speed_limits:
            if o.has(*obj.key):
                v = self.read(*obj.key)
                rep.append(Value(obj.name, v, "rpm", DRIVE, f"{obj}", f"a further motor speed limit ({p.name} profile)"))
                if v > 0:
                    lowest = min(lowest, float(v))
        rep.append(Value("motor speed limit", lowest, "rpm", PROFILE if lowest < speed else src,
                         "lowest of the above", f"= {units.drum_speed_rad_s(lowest):.4g} rad/s at the drum"))
        # torque slope
        ts = p.torque_slope
        if ts is not None and o.has(*ts.key):
            if s.given("torque_slope_permille_per_s"):
                slope = self.write_verify(*ts.key, s.torque_slope_permille_per_s, "torque slope")
                rep.append(Value("torque slope", slope, "per mille/s", CONFIGURATION,
                                 f"{self.key('torque_slope_permille_per_s')} -> {ts}"))
            else:
                rep.append(Value("torque slope", self.read(*ts.key), "per mille/s", DRIVE, f"{ts}"))
        else:
            rep.append(Value("torque slope", "none", "", PROFILE, f"{p.name} profile (no 6087h)",
                             "the drive applies the target torque at once"))
        # the drive's own polarity
        po = p.polarity
        if po is not None and o.has(*po.key):
            if s.given("polarity_object"):
                v = self.write_verify(*po.key, s.polarity_object, "polarity")
                rep.append(Value("polarity object", f"0x{v:02X}", "", CONFIGURATION, f"{self.key('polarity_object')} -> {po}"))
            else:
                v = self.read(*po.key)
                rep.append(Value("polarity object", f"0x{v:02X}", "", DRIVE, f"{po}",
                                 "the drive inverts its own counts" if v else ""))
        units = DriveUnits(increments_per_motor_rev=units.increments_per_motor_rev, gear_ratio=units.gear_ratio,
                           velocity_unit=units.velocity_unit, rated_torque_Nm=units.rated_torque_Nm,
                           max_torque_permille=max_pm, sign=units.sign)
        return ResolvedDrive(units, float(speed), lowest, units.max_permille * units.Nm_per_permille,
                             s.heartbeat_producer_ms)

    def _cycle_and_outputs(self) -> None:
        o, rep = self.o, self.report.cycle
        val, exp = self.interpolation
        if o.has(c.OD_INTERPOLATION_TIME_PERIOD, 1):
            self.write_verify(c.OD_INTERPOLATION_TIME_PERIOD, 1, val, "interpolation period value")
            self.write_verify(c.OD_INTERPOLATION_TIME_PERIOD, 2, exp, "interpolation period index")
            rep.append(Value("interpolation period", f"{val}e{exp}", "s", CONFIGURATION, "the control period -> 60C2h"))
        if o.has(c.OD_COMM_CYCLE_PERIOD):
            us = round(self.period_s * 1e6)
            self.write_verify(c.OD_COMM_CYCLE_PERIOD, 0, us, "communication cycle period")
            rep.append(Value("communication cycle period", us, "us", CONFIGURATION, "the control period -> 1006h"))
        self.write_verify(c.OD_DIGITAL_OUTPUTS, 1, c.DO_SET_BRAKE, "digital outputs (brake engaged)")
        rep.append(Value("brake", "engaged", "", CONFIGURATION, "60FEh:01 bit 0 = 1", "released only once enabled"))

    def _pdos(self) -> None:
        o, n = self.o, self.n
        for p in self.layout:
            if not o.has(p.comm_index, 1):
                continue                       # the drive has no such PDO: nothing to disable
            cob = p.cob_id(n)
            w = self.write_verify
            w(p.comm_index, 1, c.COB_ID_INVALID | cob, f"{p.name} COB-ID (disabled)", mask=~c.COB_ID_NO_RTR)
            if not p.entries:
                self.report.pdos.append(f"{p.name} disabled")
                continue
            w(p.comm_index, 2, p.transmission_type, f"{p.name} transmission type")
            w(p.map_index, 0, 0, f"{p.name} number of mapped objects")
            for k, (index, sub, bits) in enumerate(p.entries, start=1):
                w(p.map_index, k, c.pdo_map_entry(index, sub, bits), f"{p.name} mapping entry {k}")
            w(p.map_index, 0, len(p.entries), f"{p.name} number of mapped objects")
            w(p.comm_index, 1, cob, f"{p.name} COB-ID (enabled)", mask=~c.COB_ID_NO_RTR)
            kind = "every SYNC" if p.transmission_type == 1 else (
                f"every {p.transmission_type} SYNCs" if p.transmission_type <= 240 else "on change")
            entries = ", ".join(f"{i:04X}h:{s:02X} {o.name(i, s)}" for i, s, _ in p.entries)
            self.report.pdos.append(f"{p.name} 0x{cob:03X} {kind}: {entries}")
