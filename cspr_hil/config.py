"""Typed, validated, immutable configuration loaded from the TOML files in ``configs/``.

A configuration directory holds::

    rig.toml           geometry (anchors, home), load, motors, tension limits, workspace, plant
    drives.toml        the three CiA 402 drives: [gateway], [defaults], [nodes.<name>] (node id,
                       vendor profile, the drive's EDS/DCF, polarity, units, limits, watchdogs)
    bus.toml           python-can interface, channel, bitrate, adapter [options], emulate
    emulator.toml      the virtual plant / CAN emulator
    controllers/*.toml controller profiles (Table 1 for ``mpc-ei``)
    scenarios/*.toml   reference scenarios (docs/method.md)

Every table is read into a frozen dataclass. Unknown keys, missing keys, wrong types or
shapes and impossible values are refused with a :class:`~cspr_hil.errors.ConfigError` naming
the file and the dotted key. Nothing here opens a bus.
"""
from __future__ import annotations

import dataclasses
import hashlib
import importlib.resources
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, get_args, get_origin, get_type_hints

import numpy as np

from .errors import ConfigError

Vec3 = tuple[float, float, float]
Mat3 = tuple[Vec3, Vec3, Vec3]

DEFAULT_CONFIG_DIR = Path(str(importlib.resources.files("cspr_hil.configs")))


class _Invalid(ValueError):
    """Raised by ``__post_init__`` validators: ``key`` is relative to the table."""

    def __init__(self, key: str, message: str):
        self.key = key
        super().__init__(message)


def _require(cond: bool, key: str, message: str) -> None:
    if not cond:
        raise _Invalid(key, message)


def _positive(value, key: str) -> None:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    _require(bool(np.all(np.isfinite(arr)) and np.all(arr > 0)), key, f"must be positive and finite, got {value!r}")


MAX_EXTENT_M = 100.0          # no coordinate of a lab rig lies this far from its origin: a unit slip (mm for m)
MAX_DRUM_RADIUS_M = 1.0       # a drum radius in metres (0.036, not 36 mm)
MAX_TENSION_N = 1e5           # 100 kN: beyond any cable of a lab rig
MIN_PERIOD_S = 5e-4           # faster than 2 kHz no CiA 402 CST cycle of three drives fits a 1 Mbit/s bus (the
                              # SYNC and the drives' PDOs alone are over 600 bits)
MAX_PERIOD_S = 0.1
UNSIGNED32_MAX = 0xFFFFFFFF
# the unit of 6076h (rated torque) of each vendor profile (cspr_hil.drivers.profiles asserts it)
PROFILE_RATED_TORQUE_UNIT = {"cia402": "mNm", "epos4": "uNm"}
INTEGER16_MAX = 0x7FFF        # 6071h target torque, per mille: the most a torque command can be


def _in_metres(value, key: str, limit: float = MAX_EXTENT_M) -> None:
    """A position in metres: finite and within ``limit`` of the origin on every axis (a value
    of hundreds is a length in millimetres)."""
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    _require(bool(np.all(np.isfinite(arr))), key, f"must be finite, got {value!r}")
    worst = float(np.max(np.abs(arr))) if arr.size else 0.0
    _require(worst <= limit, key, f"{worst:g} m is no coordinate of this rig (more than {limit:g} m from its origin): "
             f"positions are in metres (a value in millimetres? divide by 1000)")


def can_frame_bits(dlc: int) -> int:
    """Worst-case bits on the wire of a classic base-format CAN data frame with ``dlc`` bytes:
    47 + 8n bits plus the stuff bits over the 34 + 8n stuffed ones, floor((34 + 8n - 1) / 4)
    (:func:`cspr_hil.drivers.bus.frame_bits` is this)."""
    n = 8 * dlc
    return 47 + n + (34 + n - 1) // 4


def interpolation_code(period_s: float) -> tuple[int, int] | None:
    """60C2h (value UNSIGNED8 1..255, power of ten INTEGER8) for a control period: 2 ms ->
    (2, -3), 500 us -> (5, -4); None when no such pair gives the period (60C2h cannot hold it)."""
    for exponent in range(0, -7, -1):
        value = round(period_s / 10.0 ** exponent)
        if 1 <= value <= 255 and abs(value * 10.0 ** exponent - period_s) <= 1e-9 * period_s:
            return value, exponent
    return None


def _nonneg(value, key: str) -> None:
    arr = np.atleast_1d(np.asarray(value, dtype=float))
    _require(bool(np.all(np.isfinite(arr)) and np.all(arr >= 0)), key, f"must be >= 0 and finite, got {value!r}")


# --------------------------------------------------------------------------------------------
# rig.toml
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Geometry:
    """Cable exit points A_i of the spools (Eq. 1) and the home point, world frame, z up."""

    anchors_m: Mat3
    home_m: Vec3

    def __post_init__(self):
        a = np.asarray(self.anchors_m)
        _in_metres(a, "anchors_m")
        _in_metres(self.home_m, "home_m")
        normal = np.cross(a[1] - a[0], a[2] - a[0])
        scale = max(np.linalg.norm(a[1] - a[0]) * np.linalg.norm(a[2] - a[0]), 1e-12)
        _require(np.linalg.norm(normal) / scale > 1e-3, "anchors_m", "the three anchors are collinear (or coincide): the robot has no workspace; move one anchor off the line")
        _require(float(np.dot(normal / np.linalg.norm(normal), np.asarray(self.home_m) - a[0])) != 0.0, "home_m", "lies in the anchor plane: forward kinematics is singular there")


@dataclass(frozen=True)
class Load:
    mass_kg: float

    def __post_init__(self):
        _positive(self.mass_kg, "mass_kg")


@dataclass(frozen=True)
class Motors:
    """Motor + drum parameters of Eq. 2 (one value per motor)."""

    inertia_kgm2: Vec3
    viscous_friction_Nms_per_rad: Vec3
    drum_radius_m: Vec3

    def __post_init__(self):
        _positive(self.inertia_kgm2, "inertia_kgm2")
        _nonneg(self.viscous_friction_Nms_per_rad, "viscous_friction_Nms_per_rad")
        _positive(self.drum_radius_m, "drum_radius_m")
        _drum_radius(self.drum_radius_m, "drum_radius_m")


def _drum_radius(value, key: str) -> None:
    r = float(np.max(np.asarray(value, dtype=float)))
    _require(r <= MAX_DRUM_RADIUS_M, key, f"a drum radius of {r:g} m? radii are in metres (0.036 for 36 mm), at most "
             f"{MAX_DRUM_RADIUS_M:g} m")


@dataclass(frozen=True)
class Cables:
    """Tension limits of Eq. 20."""

    tension_min_N: float
    tension_max_N: float

    def __post_init__(self):
        _nonneg(self.tension_min_N, "tension_min_N")
        _positive(self.tension_max_N, "tension_max_N")
        _require(self.tension_max_N <= MAX_TENSION_N, "tension_max_N", f"{self.tension_max_N:g} N is beyond any cable of "
                 f"a lab rig (at most {MAX_TENSION_N:g} N); T_max is in newtons and must be what the drives can pull "
                 f"(drum torque limit / drum radius)")
        _require(self.tension_min_N < self.tension_max_N, "tension_min_N", f"must be below tension_max_N ({self.tension_min_N} >= {self.tension_max_N})")


@dataclass(frozen=True)
class Workspace:
    """Axis-aligned box the load must stay in (safety supervisor, reference check)."""

    min_m: Vec3
    max_m: Vec3

    def __post_init__(self):
        lo, hi = np.asarray(self.min_m), np.asarray(self.max_m)
        _in_metres(lo, "min_m")
        _in_metres(hi, "max_m")
        _require(bool(np.all(lo < hi)), "min_m", f"must be below max_m on every axis ({self.min_m} vs {self.max_m})")

    def contains(self, p) -> bool:
        p = np.asarray(p)
        return bool(np.all(p >= np.asarray(self.min_m)) and np.all(p <= np.asarray(self.max_m)))


@dataclass(frozen=True)
class PlantParams:
    """The emulated robot's *true* parameters (they may differ from the controller's nominal
    ones to study model mismatch). Empty values mean "equal to the nominal rig".

    ``drum_radius_m`` and ``anchors_m`` model a calibration error: the plant winds its cables
    on drums of that radius from those exit points, while the gateway's kinematics keep the
    nominal [motors] and [geometry] values (the encoders are still zeroed with the load at
    home, so the two agree there and nowhere else)."""

    mass_kg: float | None = None
    inertia_kgm2: Vec3 | None = None
    viscous_friction_Nms_per_rad: Vec3 | None = None
    coulomb_friction_Nm: Vec3 = (0.0, 0.0, 0.0)
    drum_radius_m: Vec3 | None = None
    anchors_m: Mat3 | None = None
    substeps: int = 1
    slack_cables: bool = True

    def __post_init__(self):
        if self.mass_kg is not None:
            _positive(self.mass_kg, "mass_kg")
        if self.inertia_kgm2 is not None:
            _positive(self.inertia_kgm2, "inertia_kgm2")
        if self.viscous_friction_Nms_per_rad is not None:
            _nonneg(self.viscous_friction_Nms_per_rad, "viscous_friction_Nms_per_rad")
        _nonneg(self.coulomb_friction_Nm, "coulomb_friction_Nm")
        if self.drum_radius_m is not None:
            _positive(self.drum_radius_m, "drum_radius_m")
            _drum_radius(self.drum_radius_m, "drum_radius_m")
        if self.anchors_m is not None:
            a = np.asarray(self.anchors_m, dtype=float)
            _in_metres(a, "anchors_m")
            normal = np.cross(a[1] - a[0], a[2] - a[0])
            scale = max(np.linalg.norm(a[1] - a[0]) * np.linalg.norm(a[2] - a[0]), 1e-12)
            _require(np.linalg.norm(normal) / scale > 1e-3, "anchors_m", "the three anchors are collinear (or coincide): move one anchor off the line")
        _require(1 <= self.substeps <= 1000, "substeps", f"must be in 1..1000, got {self.substeps}")


@dataclass(frozen=True)
class RigConfig:
    geometry: Geometry
    load: Load
    motors: Motors
    cables: Cables
    workspace: Workspace
    plant: PlantParams = field(default_factory=PlantParams)
    gravity_m_s2: float = 9.81

    def __post_init__(self):
        _positive(self.gravity_m_s2, "gravity_m_s2")
        _require(0.1 <= self.gravity_m_s2 <= 100.0, "gravity_m_s2", f"{self.gravity_m_s2:g} m/s^2 is no gravity (9.81 on "
                 f"Earth): it is in m/s^2")
        if not self.workspace.contains(self.geometry.home_m):
            raise _Invalid("geometry.home_m", f"{self.geometry.home_m} is outside the workspace box {self.workspace.min_m}..{self.workspace.max_m}")
        a, home = np.asarray(self.geometry.anchors_m, float), np.asarray(self.geometry.home_m, float)
        # the load hangs at home on three pulling cables: V(p) T = m g has T > 0 (Eq. 1 at rest)
        u = a - home
        u = u / np.linalg.norm(u, axis=1, keepdims=True)
        try:
            T = np.linalg.solve(u.T, np.array([0.0, 0.0, self.load.mass_kg * self.gravity_m_s2]))
        except np.linalg.LinAlgError:
            T = np.full(3, -1.0)
        if not np.all(T > 0):
            k = int(np.argmin(T))
            raise _Invalid("geometry.home_m", f"the load cannot hang at home {tuple(self.geometry.home_m)} m: cable {k + 1} "
                           f"would have to push ({T[k]:.3g} N by Eq. 1 at rest); home lies below the anchors (z up) and "
                           f"inside their triangle")
        # the box stays on home's side of the anchor plane (crossing it passes a singular pose)
        n = np.cross(a[1] - a[0], a[2] - a[0])
        n = n / np.linalg.norm(n)
        if np.dot(n, home - a[0]) < 0:
            n = -n
        lo, hi = np.asarray(self.workspace.min_m, float), np.asarray(self.workspace.max_m, float)
        nearest = np.where(n > 0, lo, hi)             # the corner of the box nearest the plane (or beyond it)
        if np.dot(n, nearest - a[0]) <= 0:
            axis = int(np.argmax(np.abs(n)))
            key = "workspace.min_m" if n[axis] > 0 else "workspace.max_m"
            raise _Invalid(key, f"the workspace box {self.workspace.min_m}..{self.workspace.max_m} reaches the anchor "
                           f"plane (the plane of the three anchors): there the cables are coplanar and the pose singular; "
                           f"keep the box on the load's side of it")

    # Convenience arrays (computed, never stored state)
    @property
    def anchors(self) -> np.ndarray:
        return np.asarray(self.geometry.anchors_m, dtype=float)

    @property
    def gravity(self) -> np.ndarray:
        return np.array([0.0, 0.0, -self.gravity_m_s2])

    def plant_mass_kg(self) -> float:
        return self.load.mass_kg if self.plant.mass_kg is None else self.plant.mass_kg

    def plant_inertia(self) -> np.ndarray:
        return np.asarray(self.motors.inertia_kgm2 if self.plant.inertia_kgm2 is None else self.plant.inertia_kgm2, dtype=float)

    def plant_friction(self) -> np.ndarray:
        v = self.plant.viscous_friction_Nms_per_rad
        return np.asarray(self.motors.viscous_friction_Nms_per_rad if v is None else v, dtype=float)


def check_period(period_s: float, key: str = "period_s") -> None:
    """A control period the bus and the drives allow: MIN_PERIOD_S..MAX_PERIOD_S, and one 60C2h
    (value 1..255 x 10^e s) and 1006h (whole microseconds) hold exactly."""
    _positive(period_s, key)
    _require(MIN_PERIOD_S <= period_s <= MAX_PERIOD_S, key,
             f"{period_s:g} s is not a control period of this gateway: {MIN_PERIOD_S * 1e3:g} ms..{MAX_PERIOD_S:g} s "
             f"(faster than {1 / MIN_PERIOD_S:.0f} Hz the SYNC and the three drives' PDOs do not fit a 1 Mbit/s CAN bus)")
    _require(interpolation_code(period_s) is not None, key,
             f"{period_s:g} s cannot be written to the drives' 60C2h (interpolation period: value 1..255 x 10^e s): "
             f"choose a whole number of 1 ms, 100 us or 10 us steps (e.g. 0.002)")


# --------------------------------------------------------------------------------------------
# controllers/*.toml
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ControllerConfig:
    """MPC parameters (Table 1) and the improvement switches. The paper's formulation is the
    default: ``embedded-integrator``, Euler (Eq. 10), r(k) held over the horizon (Eq. 19).

    ``mass_estimate``: what the run does with the mass the rig actually carries.
    ``"off"``: the nominal [load] mass everywhere (the paper's exact model; the brakes open onto
    the nominal static tensions and tracking starts 30 ms later). ``"hold"``: after the brakes
    open the load is held still at its pose by the position loop until at rest, the mass is
    estimated from the drives' torque actual (V T = m g) and used by that hold, the tensions
    handed to the MPC and the stop's hold; the MPC's model keeps the nominal mass. ``"model"``:
    as ``"hold"``, and the MPC's model (G(p) = V(p)/m, the tension feedforward) uses the
    estimate too.

    ``coulomb_friction_Nm``: the Coulomb friction per motor that Eq. 22 compensates,
    C_m += f_c sign(theta_dot_ref) (the sign ramped over +-0.002 rad/s); zero (the default) is
    the paper's Eq. 22. ``cspr-hil identify`` measures it."""

    formulation: Literal["embedded-integrator", "classical"]
    period_s: float
    prediction_horizon: int
    control_horizon: int
    weight_output: float
    weight_increment: float
    solver: Literal["piqp", "hildreth"] = "piqp"
    discretisation: Literal["euler", "zoh"] = "euler"
    reference_preview: bool = False
    tension_feedforward: bool = False
    delay_compensation: bool = False
    motor_inertia_in_model: bool = False
    mass_estimate: Literal["off", "hold", "model"] = "hold"
    coulomb_friction_Nm: Vec3 = (0.0, 0.0, 0.0)
    description: str = ""

    def __post_init__(self):
        check_period(self.period_s, "period_s")
        _require(self.prediction_horizon >= 1, "prediction_horizon", "must be >= 1")
        _require(self.control_horizon >= 1, "control_horizon", "must be >= 1")
        _require(self.control_horizon <= self.prediction_horizon, "control_horizon", f"N_c = {self.control_horizon} must not exceed N_p = {self.prediction_horizon}")
        _require(self.prediction_horizon <= 2000, "prediction_horizon", "must be <= 2000")
        _positive(self.weight_output, "weight_output")
        _positive(self.weight_increment, "weight_increment")
        _nonneg(self.coulomb_friction_Nm, "coulomb_friction_Nm")

    def with_period(self, period_s: float) -> "ControllerConfig":
        """The profile at another control rate, keeping the prediction horizon's *duration*
        (Table 1: 60 x 2 ms = 0.12 s becomes 120 x 1 ms at 1 kHz; a 60-sample horizon at
        1 kHz is too short for this load and the loop goes unstable)."""
        if period_s == self.period_s:
            return self
        try:
            check_period(period_s, "period_s")
        except _Invalid as e:
            raise ConfigError("control rate", "period_s", f"1 / rate = {period_s:g} s: {e}") from None
        Np = max(self.control_horizon, int(round(self.prediction_horizon * self.period_s / period_s)))
        return dataclasses.replace(self, period_s=period_s, prediction_horizon=Np)


# --------------------------------------------------------------------------------------------
# scenarios/*.toml
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class ScenarioConfig:
    """One reference scenario (docs/method.md). Offsets are relative to ``start_m`` (default: home).

    kinds: ``step`` (step_time_s, offset_m), ``line`` (offset_m, move_s, dwell_before_s,
    dwell_after_s), ``circle`` (radius_m, move_s, dwell_before_s, dwell_after_s),
    ``lemniscate`` (Gerono's figure eight about the start point; radius_m = its half-width a,
    move_s, dwell_before_s, dwell_after_s), ``lissajous`` (an excitation path for
    ``cspr-hil identify``: amplitude_m, frequency_hz, phase_rad per axis, duration_s, ramp_s),
    ``csv`` (file: columns t,x,y,z).
    """

    kind: Literal["step", "line", "circle", "lemniscate", "lissajous", "csv"]
    name: str = ""
    description: str = ""
    start_m: Vec3 | None = None
    offset_m: Vec3 = (0.0, 0.0, 0.0)
    step_time_s: float = 0.5
    duration_s: float = 0.0
    move_s: float = 3.0
    dwell_before_s: float = 0.0
    dwell_after_s: float = 0.0
    radius_m: float = 0.0
    amplitude_m: Vec3 = (0.0, 0.0, 0.0)
    frequency_hz: Vec3 = (0.0, 0.0, 0.0)
    phase_rad: Vec3 = (0.0, 0.0, 0.0)
    ramp_s: float = 1.0
    file: str = ""

    def __post_init__(self):
        for k in ("start_m", "offset_m", "radius_m", "amplitude_m"):
            if getattr(self, k) is not None:
                _in_metres(getattr(self, k), k)
        _nonneg(self.dwell_before_s, "dwell_before_s")
        _nonneg(self.dwell_after_s, "dwell_after_s")
        _nonneg(self.duration_s, "duration_s")
        if self.kind == "step":
            _positive(self.duration_s, "duration_s")
            _require(0 <= self.step_time_s < self.duration_s, "step_time_s", "must lie within [0, duration_s)")
        if self.kind in ("line", "circle", "lemniscate"):
            _positive(self.move_s, "move_s")
        if self.kind in ("circle", "lemniscate"):
            _positive(self.radius_m, "radius_m")
        if self.kind == "lissajous":
            _positive(self.duration_s, "duration_s")
            _positive(self.ramp_s, "ramp_s")
            _nonneg(self.amplitude_m, "amplitude_m")
            _nonneg(self.frequency_hz, "frequency_hz")
            _require(bool(np.any(np.asarray(self.amplitude_m) > 0)), "amplitude_m", "a lissajous path needs a non-zero amplitude on some axis")
            _require(2 * self.ramp_s <= self.duration_s, "ramp_s", f"the ramps in and out (2 x {self.ramp_s} s) must fit in duration_s = {self.duration_s} s")
            _require(bool(np.all(np.isfinite(self.phase_rad))), "phase_rad", "must be finite")
        if self.kind == "csv":
            _require(bool(self.file), "file", "a csv scenario needs file = 'path.csv'")


# --------------------------------------------------------------------------------------------
# bus.toml
# --------------------------------------------------------------------------------------------
BusOption = typing.Union[bool, int, float, str]


@dataclass(frozen=True)
class BusConfig:
    """python-can bus: ``interface``, ``channel``, ``bitrate`` and the adapter's own keyword
    arguments (``options``, e.g. pcan ``device_id``, slcan ``tty_baudrate``) are passed to
    ``can.Bus`` unchanged. ``emulate``: the built-in emulator plays the drives on this bus, in
    this process (python-can's in-process ``virtual`` interface only: on a real bus it would
    answer next to the drives)."""

    interface: str = "virtual"
    channel: str = "cspr-hil"
    bitrate: int = 1_000_000
    emulate: bool = False
    options: tuple[tuple[str, BusOption], ...] = ()

    def __post_init__(self):
        import can  # noqa: PLC0415 - import only to check the name; no bus is opened

        _require(self.interface in can.interfaces.VALID_INTERFACES, "interface", f"unknown python-can interface {self.interface!r}; valid: {', '.join(sorted(can.interfaces.VALID_INTERFACES))}")
        _require(bool(self.channel), "channel", "must not be empty")
        _require(10_000 <= self.bitrate <= 1_000_000, "bitrate", f"classic CAN bitrate 10 kbit/s..1 Mbit/s, got {self.bitrate}")
        _require(not self.emulate or self.interface == "virtual", "emulate",
                 f"the built-in emulator runs on python-can's in-process 'virtual' interface only (on "
                 f"{self.interface!r} it would answer next to real drives): set emulate = false for the rig, or run "
                 f"`cspr-hil emulate` as its own process on a virtual CAN device")
        for k, _ in self.options:
            _require(k not in ("interface", "channel", "bitrate", "bustype", "context"), f"options.{k}",
                     f"set {k} with the bus.toml key of that name, not in [options]")

    def kwargs(self) -> dict:
        """The adapter keyword arguments (``[options]``) as a dict for ``can.Bus``."""
        return dict(self.options)


# --------------------------------------------------------------------------------------------
# drives.toml: [gateway], [defaults], [nodes.<name>] (one table per drive, in cable order)
# --------------------------------------------------------------------------------------------
DRIVE_PROFILES = ("cia402", "epos4")          # cspr_hil.drivers.profiles holds what each one means
SHIPPED_EDS = str(DEFAULT_CONFIG_DIR / "cspr_drive.eds")


def _gear_fits_6091(gear: float, key: str) -> None:
    """6091h holds the gear as motor revolutions (sub1) per shaft revolutions (sub2), both
    UNSIGNED32: the ratio must be such a fraction to 1e-9."""
    from fractions import Fraction  # noqa: PLC0415

    ok = 1.0 / UNSIGNED32_MAX <= gear <= UNSIGNED32_MAX
    if ok:
        f = Fraction(gear).limit_denominator(max(1, int(UNSIGNED32_MAX / max(gear, 1.0))))
        ok = f.numerator <= UNSIGNED32_MAX and f.denominator <= UNSIGNED32_MAX and abs(float(f) - gear) <= 1e-9 * gear
    _require(ok, key, f"{gear:g} does not fit 6091h (motor revolutions / shaft revolutions, both UNSIGNED32)")


@dataclass(frozen=True)
class DriveSettings:
    """One drive: its node id, the vendor profile, its own EDS/DCF, polarity, units and limits.

    A unit or limit left out (None) is taken from the drive at bring-up; one given is written
    to the drive (limits) or checked against it (units), and the bring-up report says which.
    ``origin`` maps each key given in drives.toml to the table it came from (``defaults`` or
    ``nodes.<name>``), so a refusal names the line to change.
    """

    name: str
    node_id: int
    profile: Literal["cia402", "epos4"] = "cia402"
    eds: str = SHIPPED_EDS                # the drive's EDS or DCF (the objects it has; a DCF's ParameterValues)
    download_parameters: bool = False     # download the DCF's ParameterValues at bring-up
    polarity: Literal["normal", "inverted"] = "normal"   # applied by the gateway (works on every drive)
    polarity_object: int | None = None    # 607Eh written on a drive that has it (None: left as it is)
    encoder_increments_per_rev: int | None = None
    gear_ratio: float | None = None       # motor revolutions per drum revolution
    velocity_unit: Literal["inc/s", "rpm"] | None = None
    rated_torque: int | None = None       # the motor's rated torque (6076h) in rated_torque_unit
    rated_torque_unit: Literal["mNm", "uNm"] | None = None   # None: the profile's unit of 6076h
    max_torque_permille: int | None = None
    max_motor_speed_rpm: int | None = None
    torque_slope_permille_per_s: int | None = None
    heartbeat_producer_ms: int = 20       # 1017h (the gateway declares a drive lost after 1.5x + 2 cycles)
    heartbeat_consumer_ms: int = 100      # 1016h: the drive watches the gateway's heartbeat
    abort_connection_option: int = 3      # 6007h
    quick_stop_option: int = 6            # 605Ah
    origin: tuple[tuple[str, str], ...] = field(default=(), compare=False, repr=False)

    def __post_init__(self):
        _require(bool(self.name) and self.name.replace("_", "").replace("-", "").isalnum(), "name",
                 f"drive names are letters, digits, '_' and '-', got {self.name!r}")
        _require(1 <= self.node_id <= 127, "node_id", f"CANopen node ids are 1..127, got {self.node_id}")
        _require(bool(self.eds), "eds", "must name the drive's EDS or DCF file")
        if self.polarity_object is not None:
            _require(self.polarity_object in (0, 0x40, 0x80, 0xC0), "polarity_object", "607Eh: 0, 0x40, 0x80 or 0xC0")
        if self.encoder_increments_per_rev is not None:
            _require(4 <= self.encoder_increments_per_rev <= UNSIGNED32_MAX, "encoder_increments_per_rev",
                     f"must fit 608Fh:01 (UNSIGNED32): 4..2^32-1 increments per motor revolution, got "
                     f"{self.encoder_increments_per_rev}")
        if self.gear_ratio is not None:
            _positive(self.gear_ratio, "gear_ratio")
            _gear_fits_6091(self.gear_ratio, "gear_ratio")
        if self.rated_torque is not None:
            _require(1 <= self.rated_torque <= 2**32 - 1, "rated_torque", "must fit 6076h (UINT32, > 0)")
        if self.max_torque_permille is not None:
            _require(1 <= self.max_torque_permille <= 65535, "max_torque_permille", "must be 1..65535 per mille of the rated torque")
        if self.max_motor_speed_rpm is not None:
            _require(1 <= self.max_motor_speed_rpm <= 2**32 - 1, "max_motor_speed_rpm", "must fit 6080h (UINT32, > 0)")
        if self.torque_slope_permille_per_s is not None:
            _require(1 <= self.torque_slope_permille_per_s <= 2**32 - 1, "torque_slope_permille_per_s", "must fit 6087h (UINT32, > 0)")
        _require(1 <= self.heartbeat_producer_ms <= 65535, "heartbeat_producer_ms", "1..65535")
        _require(1 <= self.heartbeat_consumer_ms <= 65535, "heartbeat_consumer_ms", "1..65535")
        _require(-32768 <= self.abort_connection_option <= 3, "abort_connection_option",
                 f"6007h (INTEGER16) is 0 no action, 1 fault, 2 disable voltage, 3 quick stop, or a negative "
                 f"manufacturer-specific code; {self.abort_connection_option} is reserved")
        _require(-32768 <= self.quick_stop_option <= 8, "quick_stop_option",
                 f"605Ah (INTEGER16) is 0..8 (CiA 402's quick stop option codes) or a negative manufacturer-specific "
                 f"code; {self.quick_stop_option} is reserved")

    @property
    def rated_torque_Nm(self) -> float | None:
        """rated_torque in N m (rated_torque_unit, default mN m); None when not given."""
        if self.rated_torque is None:
            return None
        return self.rated_torque * (1e-6 if self.rated_torque_unit == "uNm" else 1e-3)

    @property
    def sign(self) -> int:
        """+1 / -1: the gateway-side polarity (drivers.units.DriveUnits.sign)."""
        return -1 if self.polarity == "inverted" else 1

    def where(self, key: str) -> str:
        """Where ``key`` is set in drives.toml: ``nodes.<name>.<key>`` or ``defaults.<key>``."""
        table = dict(self.origin).get(key, f"nodes.{self.name}")
        return f"{table}.{key}"

    def given(self, key: str) -> bool:
        """Whether drives.toml (or the caller) set ``key`` for this drive."""
        return getattr(self, key) is not None


MAX_MISSED_FEEDBACK = 50        # consecutive cycles without a drive's feedback, at most (0.1 s at 500 Hz)
SDO_TIMEOUT_RANGE_S = (1e-3, 60.0)

# the DrivesConfig keys that are not per drive (the [gateway] table)
_GATEWAY_KEYS = ("velocity_source", "gateway_node_id", "gateway_heartbeat_ms", "feedback_timeout_s",
                 "max_missed_feedback", "enable_timeout_cycles", "sdo_timeout_s")


@dataclass(frozen=True)
class DrivesConfig:
    """The three CiA 402 drives (``nodes``, in cable order: cable 1, 2, 3) and the gateway's
    settings for all of them (``[gateway]`` in drives.toml). ``file`` is where it was read."""

    nodes: tuple[DriveSettings, DriveSettings, DriveSettings]
    velocity_source: Literal["pdo", "position-difference"] = "pdo"
    gateway_node_id: int = 127
    gateway_heartbeat_ms: int = 20
    feedback_timeout_s: float = 0.0008
    max_missed_feedback: int = 3
    enable_timeout_cycles: int = 200
    sdo_timeout_s: float = 0.3
    file: str = field(default="drives.toml", compare=False)

    def __post_init__(self):
        nodes = self.nodes
        _require(len(nodes) == 3, "nodes", f"a 3-cable robot has three drives (one table per cable), got {len(nodes)}")
        ids = tuple(d.node_id for d in nodes)
        for i, d in enumerate(nodes):
            if d.node_id in ids[:i]:
                raise _Invalid(d.where("node_id"), f"drive '{d.name}': duplicate node id {d.node_id} (node ids {ids}): "
                               f"each drive needs its own")
            if d.node_id == self.gateway_node_id:
                raise _Invalid(d.where("node_id"), f"drive '{d.name}': {d.node_id} is the gateway's node id "
                               f"(gateway.gateway_node_id)")
            if d.heartbeat_consumer_ms <= self.gateway_heartbeat_ms:
                raise _Invalid(d.where("heartbeat_consumer_ms"), f"drive '{d.name}': {d.heartbeat_consumer_ms} ms must exceed gateway."
                               f"gateway_heartbeat_ms ({self.gateway_heartbeat_ms} ms) or drive '{d.name}' trips on a healthy gateway")
        names = [d.name for d in nodes]
        _require(len(set(names)) == 3, "nodes", f"duplicate drive names {names}")
        _require(1 <= self.gateway_node_id <= 127, "gateway.gateway_node_id", "must be 1..127")
        _require(1 <= self.gateway_heartbeat_ms <= 65535, "gateway.gateway_heartbeat_ms", "1..65535")
        _positive(self.feedback_timeout_s, "gateway.feedback_timeout_s")
        _require(self.feedback_timeout_s <= MAX_PERIOD_S, "gateway.feedback_timeout_s",
                 f"{self.feedback_timeout_s:g} s is no wait within a control cycle (at most {MAX_PERIOD_S:g} s; it is "
                 f"capped at 0.75 Ts)")
        _require(1 <= self.max_missed_feedback <= MAX_MISSED_FEEDBACK, "gateway.max_missed_feedback",
                 f"must be 1..{MAX_MISSED_FEEDBACK} cycles (the rig runs blind meanwhile), got {self.max_missed_feedback}")
        _require(self.enable_timeout_cycles >= 1, "gateway.enable_timeout_cycles", "must be >= 1")
        _positive(self.sdo_timeout_s, "gateway.sdo_timeout_s")
        _require(SDO_TIMEOUT_RANGE_S[0] <= self.sdo_timeout_s <= SDO_TIMEOUT_RANGE_S[1], "gateway.sdo_timeout_s",
                 f"must be {SDO_TIMEOUT_RANGE_S[0]:g}..{SDO_TIMEOUT_RANGE_S[1]:g} s (a drive answers an SDO request "
                 f"within a few ms), got {self.sdo_timeout_s:g}")

    @property
    def node_ids(self) -> tuple[int, int, int]:
        return tuple(d.node_id for d in self.nodes)

    def node(self, name_or_id) -> DriveSettings:
        for d in self.nodes:
            if name_or_id in (d.name, d.node_id):
                return d
        raise KeyError(name_or_id)

    @classmethod
    def of(cls, node_ids=(1, 2, 3), names=None, **values) -> "DrivesConfig":
        """Three drives sharing ``values`` (gateway keys go to the gateway): for code and tests."""
        gw = {k: values.pop(k) for k in list(values) if k in _GATEWAY_KEYS or k == "file"}
        names = names or tuple(f"drive{i + 1}" for i in range(len(node_ids)))
        return cls(tuple(DriveSettings(name=nm, node_id=n, **values) for nm, n in zip(names, node_ids)), **gw)

    def replace_all(self, **changes) -> "DrivesConfig":
        """The same drives with ``changes`` (a gateway key, or a drive key applied to every drive;
        ``node_ids`` renumbers the drives in order)."""
        gw = {k: changes.pop(k) for k in list(changes) if k in _GATEWAY_KEYS or k == "file"}
        ids = changes.pop("node_ids", None)
        nodes = tuple(dataclasses.replace(d, **changes) for d in self.nodes)
        if ids is not None:
            nodes = tuple(dataclasses.replace(d, node_id=n) for d, n in zip(nodes, ids))
        return dataclasses.replace(self, nodes=nodes, **gw)

    def replace_node(self, name_or_id, **changes) -> "DrivesConfig":
        """The same drives with ``changes`` applied to one of them."""
        target = self.node(name_or_id)
        return dataclasses.replace(self, nodes=tuple(dataclasses.replace(d, **changes) if d is target else d
                                                     for d in self.nodes))


def load_drives(path: Path) -> DrivesConfig:
    """drives.toml: ``[gateway]``, ``[defaults]`` (shared by every drive) and one ``[nodes.<name>]``
    table per drive (cable order), as ros2_canopen's bus configuration has defaults and nodes."""
    file = str(path)
    raw = _read_toml(path)
    for k in raw:
        if k not in ("gateway", "defaults", "nodes"):
            hint = " (this is the flat layout of an older drives.toml: shared values now go in [defaults], " \
                   "each drive in [nodes.<name>] with its node_id, the gateway's in [gateway])" if k == "node_ids" else ""
            raise ConfigError(file, k, f"unknown key; drives.toml holds [gateway], [defaults] and [nodes.<name>] tables{hint}")
    for k in ("gateway", "defaults", "nodes"):
        if k in raw and not isinstance(raw[k], dict):
            raise ConfigError(file, k, f"must be a table, got {raw[k]!r}")
    hints = get_type_hints(DriveSettings)
    per_drive = [f.name for f in dataclasses.fields(DriveSettings) if f.name not in ("name", "origin")]
    gw_hints = get_type_hints(DrivesConfig)
    gateway = {}
    for k, v in raw.get("gateway", {}).items():
        if k not in _GATEWAY_KEYS:
            raise ConfigError(file, f"gateway.{k}", f"unknown key; allowed here: {', '.join(_GATEWAY_KEYS)}")
        gateway[k] = _coerce(gw_hints[k], v, file, f"gateway.{k}")
    defaults = raw.get("defaults", {})
    for k in defaults:
        if k == "node_id":
            raise ConfigError(file, "defaults.node_id", "each drive has its own node id: set it in its [nodes.<name>] table")
        if k not in per_drive:
            raise ConfigError(file, f"defaults.{k}", f"unknown key; allowed here: {', '.join(per_drive[1:])}")
    nodes_raw = raw.get("nodes", {})
    if len(nodes_raw) != 3:
        raise ConfigError(file, "nodes", f"a 3-cable robot has three drives: give one [nodes.<name>] table per cable, in "
                          f"cable order (got {len(nodes_raw)}: {', '.join(nodes_raw) or 'none'})")
    nodes = []
    for name, table in nodes_raw.items():
        if not isinstance(table, dict):
            raise ConfigError(file, f"nodes.{name}", f"must be a table, got {table!r}")
        for k in table:
            if k not in per_drive:
                raise ConfigError(file, f"nodes.{name}.{k}", f"drive {name!r}: unknown key; allowed here: {', '.join(per_drive)}")
        merged = {**defaults, **table}
        origin = {k: ("defaults" if k not in table else f"nodes.{name}") for k in merged}
        where = {k: f"{origin[k]}.{k}" for k in merged}
        if "node_id" not in merged:
            raise ConfigError(file, f"nodes.{name}.node_id", f"missing (required): the CANopen node id of drive {name!r}")
        kwargs = {}
        for k, v in merged.items():
            if k == "polarity" and isinstance(v, int) and not isinstance(v, bool):
                raise ConfigError(file, where[k], f"polarity is 'normal' or 'inverted' (the gateway applies it); the "
                                  f"607Eh byte {v} goes in polarity_object")
            try:
                kwargs[k] = _coerce(hints[k], v, file, where[k])
            except ConfigError as e:
                raise ConfigError(file, e.key, f"drive {name!r}: {e.message}") from None
        if "eds" in kwargs:
            eds = Path(kwargs["eds"]).expanduser()
            eds = eds if eds.is_absolute() else (path.parent / eds)
            if not eds.is_file():
                raise ConfigError(file, where["eds"], f"drive {name!r}: EDS/DCF file {eds} not found (paths are relative "
                                  f"to {path.parent})")
            kwargs["eds"] = str(eds.resolve())
        try:
            nodes.append(DriveSettings(name=name, origin=tuple(origin.items()), **kwargs))
        except _Invalid as e:
            raise ConfigError(file, where.get(e.key, f"nodes.{name}.{e.key}"), f"drive {name!r}: {e}") from None
    try:
        return DrivesConfig(tuple(nodes), file=file, **gateway)
    except _Invalid as e:
        raise ConfigError(file, e.key, str(e)) from None


# --------------------------------------------------------------------------------------------
# emulator.toml
# --------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class EmulatedDrive:
    """The emulated rig's own facts about one drive (``[drives.<name>]`` in emulator.toml):
    how its motor is mounted, what its memory holds differently from its EDS/DCF, and hardware
    that disagrees with the drive's own objects (a wrong encoder or gearbox fitted: the drive
    counts the encoder's real increments and the drum gets the real gear's torque, whatever its
    608Fh / 6091h, or its vendor's objects, say; what commissioning must find)."""

    mounting: Literal["normal", "inverted"] = "normal"   # inverted: positive motor torque unwinds the cable
    parameters: dict[str, int] = field(default_factory=dict)   # "6091:01" = 35 (hex index:sub)
    encoder_increments_per_rev: int | None = None   # the motor's encoder, if not what the drive's object says
    gear_ratio: float | None = None                 # the gearbox fitted, if not what the drive's objects say

    def __post_init__(self):
        for k in self.parameters:
            parse_object_key(k, "parameters")
        if self.encoder_increments_per_rev is not None:
            _require(4 <= self.encoder_increments_per_rev <= 2**32 - 1, "encoder_increments_per_rev", "must be 4..2^32-1")
        if self.gear_ratio is not None:
            _positive(self.gear_ratio, "gear_ratio")

    def parameter_values(self) -> dict[tuple[int, int], int]:
        return {parse_object_key(k, "parameters"): v for k, v in self.parameters.items()}


def parse_object_key(text: str, key: str = "") -> tuple[int, int]:
    """``"6091:01"`` or ``"6091h:01"`` or ``"0x6091:1"`` -> (0x6091, 1) (hex index, hex subindex)."""
    t = text.strip().lower().replace("0x", "")
    idx, _, sub = t.partition(":")
    try:
        index, subindex = int(idx.rstrip("h"), 16), int(sub.rstrip("h") or "0", 16)
    except ValueError:
        raise _Invalid(f"{key}.{text}" if key else text, f"object {text!r} is not 'index:sub' in hex, e.g. '6091:01'") from None
    if not (0 <= index <= 0xFFFF and 0 <= subindex <= 0xFF):
        raise _Invalid(f"{key}.{text}" if key else text, f"object {text!r} is out of range")
    return index, subindex


@dataclass(frozen=True)
class EmulatorConfig:
    """The virtual CAN plant emulator (sim/): it plays each drive of drives.toml from that
    drive's own EDS/DCF and profile; ``drives`` holds the emulated rig's per-drive facts."""

    timing: Literal["lockstep", "realtime"] = "realtime"
    wire_time: bool = True
    brakes: bool = True
    reply_delay_s: float = 0.0
    start_position_m: Vec3 | None = None       # where the load hangs at power-on (default: home)
    drives: dict[str, EmulatedDrive] = field(default_factory=dict)

    def __post_init__(self):
        _nonneg(self.reply_delay_s, "reply_delay_s")
        if self.start_position_m is not None:
            _in_metres(self.start_position_m, "start_position_m")

    def drive(self, name: str) -> EmulatedDrive:
        return self.drives.get(name) or EmulatedDrive()


@dataclass(frozen=True)
class Config:
    """Everything a run needs, loaded once from one directory."""

    directory: Path
    rig: RigConfig
    bus: BusConfig
    drives: DrivesConfig
    emulator: EmulatorConfig
    controllers: dict[str, ControllerConfig]
    scenarios: dict[str, ScenarioConfig]

    def controller(self, name: str) -> ControllerConfig:
        if name not in self.controllers:
            raise ConfigError(str(self.directory / "controllers"), name, f"no controller profile {name!r}; have {', '.join(sorted(self.controllers))}")
        return self.controllers[name]

    def scenario(self, name_or_file: str) -> ScenarioConfig:
        """A scenario of ``scenarios/`` by name, or a .toml / .csv file; refused (ConfigError
        naming the file and the key) when its extent leaves the workspace box of rig.toml."""
        if name_or_file in self.scenarios:
            sc = self.scenarios[name_or_file]
            check_scenario_fits(sc, self.rig, str(self.directory / "scenarios" / f"{name_or_file}.toml"))
            return sc
        path = Path(name_or_file)
        if path.suffix == ".toml" and path.exists():
            sc = load_scenario_file(path)
            check_scenario_fits(sc, self.rig, str(path))
            return sc
        if path.suffix == ".csv" and path.exists():
            return ScenarioConfig(kind="csv", name=path.stem, file=str(path.resolve()))
        raise ConfigError(name_or_file, "", f"not a scenario name ({', '.join(sorted(self.scenarios))}) nor an existing .toml/.csv file")


def _point(p) -> str:
    return "(" + ", ".join(f"{float(x):.4g}" for x in p) + ")"


def check_scenario_fits(sc: ScenarioConfig, rig: RigConfig, file: str) -> None:
    """The scenario's extent (its start, the end of a line or step, a circle's or lemniscate's
    width, a Lissajous path's amplitudes) inside the workspace box: refused naming the key
    (the path itself is checked sample by sample before the start, too)."""
    ws = rig.workspace
    start = np.asarray(rig.geometry.home_m if sc.start_m is None else sc.start_m, float)
    box = f"the workspace box {ws.min_m}..{ws.max_m} of rig.toml"
    if not ws.contains(start):
        raise ConfigError(file, "start_m", f"the start {_point(start)} m is outside {box}")
    if sc.kind in ("step", "line"):
        end = start + np.asarray(sc.offset_m, float)
        if not ws.contains(end):
            raise ConfigError(file, "offset_m", f"the {sc.kind} ends at {_point(end)} m (start + offset_m), "
                              f"outside {box}")
        return
    if sc.kind == "circle":
        reach, key = np.array([sc.radius_m, sc.radius_m, 0.0]), "radius_m"
    elif sc.kind == "lemniscate":
        reach, key = np.array([sc.radius_m, sc.radius_m / 2, 0.0]), "radius_m"
    elif sc.kind == "lissajous":
        reach, key = np.asarray(sc.amplitude_m, float), "amplitude_m"
    else:
        return
    for corner in (start - reach, start + reach):
        if not ws.contains(corner):
            raise ConfigError(file, key, f"the {sc.kind} about {_point(start)} m reaches "
                              f"{_point(corner)} m ({key} = {getattr(sc, key)}), outside {box}: lengths "
                              f"are in metres")


# --------------------------------------------------------------------------------------------
# generic loader
# --------------------------------------------------------------------------------------------
def _coerce(tp, value, file: str, key: str):
    origin = get_origin(tp)
    if origin in (typing.Union, getattr(__import__("types"), "UnionType", None)):
        args = [a for a in get_args(tp) if a is not type(None)]
        return _coerce(args[0], value, file, key)
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(file, key, f"must be one of {', '.join(map(repr, get_args(tp)))}, got {value!r}")
        return value
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"must be a table, got {type(value).__name__} {value!r}")
        vt = get_args(tp)[1]
        return {str(k): _coerce(vt, v, file, f"{key}.{k}") for k, v in value.items()}
    if origin is tuple:
        args = get_args(tp)
        if not isinstance(value, list):
            raise ConfigError(file, key, f"must be an array of {len(args)} values, got {type(value).__name__} {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(args[0], v, file, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(file, key, f"must have {len(args)} entries, got {len(value)}")
        return tuple(_coerce(a, v, file, f"{key}[{i}]") for i, (a, v) in enumerate(zip(args, value)))
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(file, key, f"must be a table, got {value!r}")
        return build(tp, value, file, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(file, key, f"must be true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(file, key, f"must be an integer, got {value!r}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(file, key, f"must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(file, key, f"must be finite, got {value!r}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(file, key, f"must be a string, got {value!r}")
        return value
    raise TypeError(f"unsupported config type {tp!r} at {key}")


def build(cls, table: dict, file: str, prefix: str = ""):
    """Build dataclass ``cls`` from a TOML table, refusing unknown or missing keys."""
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    join = (lambda k: f"{prefix}.{k}") if prefix else (lambda k: k)
    for k in table:
        if k not in fields:
            raise ConfigError(file, join(k), f"unknown key; allowed here: {', '.join(fields)}")
    kwargs = {}
    for name, f in fields.items():
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(file, join(name), "missing (required)")
            continue
        kwargs[name] = _coerce(hints[name], table[name], file, join(name))
    try:
        return cls(**kwargs)
    except _Invalid as e:
        raise ConfigError(file, join(e.key), str(e)) from None


def _read_toml(path: Path) -> dict:
    try:
        data = Path(path).read_bytes()
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as e:
            line = data[:e.start].count(b"\n") + 1
            col = e.start - (data.rfind(b"\n", 0, e.start) + 1) + 1
            raise ConfigError(str(path), "", f"not valid TOML: byte 0x{data[e.start]:02X} at line {line}, column {col} "
                              f"is not UTF-8 text") from None
        return tomllib.loads(text)
    except FileNotFoundError:
        raise ConfigError(str(path), "", "file not found; every config directory needs it (copy it from configs/)") from None
    except PermissionError as e:
        raise ConfigError(str(path), "", f"unreadable: {e}") from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(str(path), "", f"not valid TOML: {e}") from None
    except OSError as e:
        raise ConfigError(str(path), "", f"unreadable: {e}") from None


def load_scenario_file(path: Path) -> ScenarioConfig:
    path = Path(path)
    sc = build(ScenarioConfig, _read_toml(path), str(path))
    updates = {}
    if not sc.name:
        updates["name"] = path.stem
    if sc.kind == "csv" and not Path(sc.file).is_absolute():
        updates["file"] = str((path.parent / sc.file).resolve())
    if sc.kind == "csv" and not Path(updates.get("file", sc.file)).exists():
        raise ConfigError(str(path), "file", f"CSV {updates.get('file', sc.file)} does not exist")
    return dataclasses.replace(sc, **updates) if updates else sc


def _load_dir_of(cls, directory: Path, loader=None) -> dict:
    if not directory.is_dir():
        raise ConfigError(str(directory), "", "directory not found")
    out = {}
    for path in sorted(directory.glob("*.toml")):
        out[path.stem] = loader(path) if loader else build(cls, _read_toml(path), str(path))
    if not out:
        raise ConfigError(str(directory), "", "holds no .toml file")
    return out


def load_bus(path: Path) -> BusConfig:
    """bus.toml: interface, channel, bitrate, emulate, and ``[options]`` (adapter keyword arguments)."""
    file = str(path)
    raw = dict(_read_toml(path))
    opts = raw.pop("options", {})
    if not isinstance(opts, dict):
        raise ConfigError(file, "options", f"must be a table of the adapter's keyword arguments, got {opts!r}")
    for k, v in opts.items():
        scalar = (bool, int, float, str)
        if not (isinstance(v, scalar) or isinstance(v, list) and all(isinstance(x, scalar) for x in v)):
            raise ConfigError(file, f"options.{k}", f"must be a number, string, boolean or an array of them "
                              f"(python-can keyword argument), got {v!r}")
    bus = build(BusConfig, raw, file)
    try:
        return dataclasses.replace(bus, options=tuple((k, tuple(v) if isinstance(v, list) else v) for k, v in opts.items()))
    except _Invalid as e:
        raise ConfigError(file, e.key, str(e)) from None


def load_emulator(path: Path, drives: DrivesConfig) -> EmulatorConfig:
    """emulator.toml; its ``[drives.<name>]`` tables must name drives of drives.toml."""
    file = str(path)
    raw = _read_toml(path)
    if "eds_file" in raw:
        raise ConfigError(file, "eds_file", "the emulator now plays each drive from its own EDS/DCF: set eds (and "
                          "profile) per drive in drives.toml ([defaults] or [nodes.<name>]) and remove eds_file here")
    emu = build(EmulatorConfig, raw, file)
    names = [d.name for d in drives.nodes]
    for name in emu.drives:
        if name not in names:
            raise ConfigError(file, f"drives.{name}", f"no drive {name!r} in drives.toml (drives: {', '.join(names)})")
    return emu


def load_config(directory: str | Path | None = None) -> Config:
    """Load and validate a whole configuration directory (default: the shipped ``configs/``)."""
    d = Path(directory) if directory is not None else DEFAULT_CONFIG_DIR
    if not d.is_dir():
        raise ConfigError(str(d), "", "configuration directory not found (use --config DIR)")
    rig = build(RigConfig, _read_toml(d / "rig.toml"), str(d / "rig.toml"))
    bus = load_bus(d / "bus.toml")
    drives = load_drives(d / "drives.toml")
    emulator = load_emulator(d / "emulator.toml", drives)
    controllers = _load_dir_of(ControllerConfig, d / "controllers")
    scenarios = _load_dir_of(ScenarioConfig, d / "scenarios", load_scenario_file)
    check_tensions_against_drives(rig, drives, str(d / "rig.toml"))
    _check_feedback_timeout(drives, bus, str(d / "bus.toml"))
    if emulator.start_position_m is not None and not rig.workspace.contains(emulator.start_position_m):
        raise ConfigError(str(d / "emulator.toml"), "start_position_m", f"{emulator.start_position_m} m is outside the "
                          f"workspace box {rig.workspace.min_m}..{rig.workspace.max_m} of rig.toml")
    return Config(d, rig, bus, drives, emulator, controllers, scenarios)


STATIC_TORQUE_MARGIN = 1.5    # = cspr_hil.executive.premotion.BRAKE_RELEASE_MARGIN (tests/test_bad_inputs.py checks)


def static_tensions_N(rig: RigConfig, pose_m, mass_kg: float | None = None) -> np.ndarray:
    """The cable tensions holding the load at rest at ``pose_m`` (Eq. 1: V(p) T = m g)."""
    a, p = np.asarray(rig.geometry.anchors_m, float), np.asarray(pose_m, float)
    u = (a - p) / np.linalg.norm(a - p, axis=1, keepdims=True)
    m = rig.load.mass_kg if mass_kg is None else mass_kg
    return np.linalg.solve(u.T, -m * rig.gravity)


def drive_torque_limit_Nm(d: DriveSettings) -> float | None:
    """The drum torque limit drives.toml sets for drive ``d`` (6076h x 6072h x gear, 6072h taken
    up to what 6071h can command), or None where the drive's own values decide (read at bring-up)."""
    if d.rated_torque is None or d.max_torque_permille is None or d.gear_ratio is None:
        return None
    unit = d.rated_torque_unit or PROFILE_RATED_TORQUE_UNIT[d.profile]
    rated_Nm = d.rated_torque * (1e-3 if unit == "mNm" else 1e-6)
    return rated_Nm * min(d.max_torque_permille, INTEGER16_MAX) / 1000.0 * d.gear_ratio


def check_tensions_against_drives(rig: RigConfig, drives: DrivesConfig, rig_file: str = "rig.toml") -> None:
    """T_min and T_max of rig.toml within what each drive's torque limit of drives.toml can pull
    (limit / drum radius): the MPC keeps every tension in [T_min, T_max], so a bound beyond a
    drive's limit is a command the supervisor would stop the run on. Only what can never work is
    refused here: a drive whose limit is left to the drive itself is checked after bring-up, and
    a limit set too low to hold the load at home (1.5x its static torque: the first run of a new
    rig with low limits, on purpose) is refused before enable by the checks before motion
    (cspr_hil.executive.premotion, exit 3), which name the per mille to set."""
    r = np.asarray(rig.motors.drum_radius_m, float)
    static = static_tensions_N(rig, rig.geometry.home_m)
    for i, d in enumerate(drives.nodes):
        limit = drive_torque_limit_Nm(d)
        if limit is None or STATIC_TORQUE_MARGIN * r[i] * static[i] > limit:
            continue
        cap = limit / r[i]
        unit = d.rated_torque_unit or PROFILE_RATED_TORQUE_UNIT[d.profile]
        for key, T in (("tension_min_N", rig.cables.tension_min_N), ("tension_max_N", rig.cables.tension_max_N)):
            if T <= cap * (1 + 1e-9):
                continue
            rated_Nm = limit / (min(d.max_torque_permille, INTEGER16_MAX) / 1000.0 * d.gear_ratio)
            need = math.ceil(T * r[i] / (rated_Nm * d.gear_ratio) * 1000.0)
            fix = (f"lower tension_max_N to at most {math.floor(cap * 10) / 10:g} N" if key == "tension_max_N" else
                   f"lower tension_min_N below {cap:.4g} N")
            raise ConfigError(rig_file, f"cables.{key}", f"{T:g} N is more than drive '{d.name}' (node {d.node_id}) can "
                              f"pull on cable {i + 1}: its torque limit {limit:.4g} N m at the drum ({drives.file} "
                              f"{d.where('rated_torque')} = {d.rated_torque} {unit} x {d.where('max_torque_permille')} = "
                              f"{d.max_torque_permille} per mille x gear {d.gear_ratio:g}) on its {r[i]:g} m drum "
                              f"gives {cap:.4g} N; {fix}, or raise max_torque_permille to at least {need}"
                              + (" (6071h commands at most 32767 per mille: a larger rated torque or gear)"
                                 if need > INTEGER16_MAX else ""))


def _check_feedback_timeout(drives: DrivesConfig, bus: BusConfig, bus_file: str) -> None:
    """The feedback deadline after SYNC must leave time for the SYNC and one feedback frame per
    drive on the wire at bus.toml's bitrate."""
    bits = can_frame_bits(0) + len(drives.nodes) * can_frame_bits(8)
    wire_s = bits / bus.bitrate
    if drives.feedback_timeout_s < wire_s:
        raise ConfigError(drives.file, "gateway.feedback_timeout_s", f"{drives.feedback_timeout_s:g} s is shorter than "
                          f"the SYNC and three feedback frames take on the wire ({bits} bits at {bus.bitrate} bit/s of "
                          f"{bus_file}: {wire_s * 1e3:.3g} ms): every cycle would miss its feedback")


def config_digest(cfg: Config) -> str:
    """A short digest of what the gateway's behaviour depends on besides the scenario and the
    controller (those travel in full): the rig and the drives. Two runs with the same digest,
    scenario and controller send the same frames (CAN log sidecars carry it)."""
    drives = dataclasses.asdict(cfg.drives)
    drives.pop("file", None)                     # where it was read, and from which table, do not matter:
    for d in drives["nodes"]:                    # what the drives' EDS/DCF files hold does
        d.pop("origin", None)
        try:
            d["eds"] = hashlib.sha256(Path(d["eds"]).read_bytes()).hexdigest()
        except OSError:
            pass
    blob = json.dumps({"rig": dataclasses.asdict(cfg.rig), "drives": drives}, sort_keys=True, default=str)
    return hashlib.sha256(blob.encode()).hexdigest()[:16]


def as_table(obj) -> dict:
    """A config dataclass as a TOML-like table (None values left out): the inverse of :func:`build`."""
    return {k: v for k, v in dataclasses.asdict(obj).items() if v is not None}
