"""CAN interface of the car: DBC codec, per-message validity, supervised receive loop, periodic sender.

Functional core (no ROS). The DBC (``config/vehicle.dbc`` by default) is read with cantools; which message
and signal carries each quantity is configuration (:class:`CanMapping`, references ``"MESSAGE.Signal"``), so
a user maps their own car's DBC without code changes. Units at the CAN edge are configuration too; every
value leaving this module is SI (m/s, rad/s, rad), except the GNSS quantities, which keep their GNSS
conventions (latitude/longitude/heading in degrees, heading 0 = north, clockwise) until
:mod:`idc_bridge.geodesy` converts them.

End-to-end protection (per message, where the mapping names the signals):

* rolling counter (8 bits in the IDC DBC): +1 (mod 2^bits) per frame. Freshness rule: a repeated counter, or
  one that goes back (a step of more than half the counter range: a replayed or delayed old frame), is
  refused and does not move the receiver's counter, so a replayed sequence never becomes current; a forward
  jump larger than ``max_counter_delta`` is refused and re-synchronises on the new value
  (``max_counter_delta = 2`` tolerates one lost frame). After a timeout (no good frame for the message's
  timeout) the next frame re-synchronises whatever its counter, and is refused itself;
* checksum (``checksum_algorithm``, computed with ``crccheck``): an 8-bit, byte-aligned signal computed over
  all OTHER payload bytes: ``crc8_j1850_id`` (default; CRC-8 SAE J1850, poly 0x1D, init 0xFF, xor-out 0xFF,
  over the CAN identifier as data ID, low byte then high byte, followed by the payload: AUTOSAR E2E profile 1
  style, so a valid frame copied onto another identifier fails), ``crc8_j1850`` (the payload only), or
  ``sum_xor`` (sum of the bytes mod 256, XOR 0xFF), or ``none``;
* DLC equal to the DBC length, decoded values inside the DBC [min, max];
* timeout: a message is invalid when no good frame arrived for ``timeout_factor`` x its cycle time
  (``GenMsgCycleTime`` of the DBC, else ``default_cycle_time_s``).

A bad frame never updates the latest values; it makes the message invalid (with the reason) until the next
good frame. Nothing here raises on bus data: errors are counted and reported.

Threads: :class:`CanReceiver` and :class:`CanSender` each own a python-can bus made from
:class:`CanBusSettings` (``socketcan``/``can0`` on the car, ``virtual`` in tests), survive
``can.CanError``/``OSError`` and reopen the bus with exponential backoff; ``open()`` before ``start()`` raises
:class:`CanBusUnavailable` (one line naming interface and channel) for a bus that cannot be opened at all.

Bus state: error frames (SocketCAN delivers them to every socket) are decoded (:func:`decode_error_frame`)
into the controller's fault-confinement state ERROR_ACTIVE / ERROR_WARNING / ERROR_PASSIVE / BUS_OFF
(:class:`BusHealth`), together with python-can's ``bus.state`` where the interface reports one;
:func:`can_report` turns a snapshot and the sender's counts into the ``/diagnostics`` key/values.
"""

from __future__ import annotations

import math
import threading
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Callable, Iterable, Literal, Mapping, NamedTuple

import can
import cantools
from crccheck.crc import Crc8SaeJ1850

from idc_planning.resources import resolve_config
from idc_planning.settings import setting

# --------------------------------------------------------------------------------------------- settings


@dataclass(frozen=True)
class CanBusSettings:
    """How to open the python-can bus: ``can.Bus(interface=, channel=, bitrate=)``."""

    interface: str = setting("socketcan", doc="python-can interface: socketcan on the car, virtual in tests")
    channel: str = setting("can0", doc="channel (socketcan device name, or any name for virtual)")
    bitrate: int = setting(
        500000, ge=10000, le=1000000, doc="bit rate [bit/s] (socketcan takes it from 'ip link', not from here)"
    )
    receive_timeout_s: float = setting(0.05, gt=0.0, le=1.0, doc="blocking recv timeout of the loops [s]")
    send_timeout_s: float = setting(0.01, gt=0.0, le=1.0, doc="send timeout per frame [s]")
    reopen_backoff_s: float = setting(0.05, gt=0.0, le=10.0, doc="first wait before reopening a failed bus [s]")
    reopen_backoff_max_s: float = setting(2.0, gt=0.0, le=60.0, doc="longest wait between reopen attempts [s]")


Unit = Literal["m/s", "km/h", "rad", "deg", "rad/s", "deg/s"]
UNIT_TO_SI: Mapping[str, float] = MappingProxyType(
    {"m/s": 1.0, "km/h": 1.0 / 3.6, "rad": 1.0, "deg": math.pi / 180.0, "rad/s": 1.0, "deg/s": math.pi / 180.0}
)


@dataclass(frozen=True)
class CanMapping:
    """Where each quantity lives in the car's DBC, its unit there, and the E2E protection.

    Signal references are ``"MESSAGE.Signal"``; an empty string means the car does not provide it (only
    for the optional quantities: altitude, fix_quality, cmd_enable, cmd_brake_request, heartbeat_state).
    """

    dbc_file: str = setting("vehicle.dbc", doc="DBC path, absolute or relative to the config folder")
    # car -> bridge
    speed: str = setting("VEHICLE_STATE.Speed", doc="longitudinal speed, positive forward")
    yaw_rate: str = setting("VEHICLE_STATE.YawRate", doc="yaw rate, positive CCW")
    steering_wheel_angle: str = setting("VEHICLE_STATE.SteeringWheelAngle", doc="steering-wheel angle, + left")
    latitude: str = setting("RTK_LATITUDE.Latitude", doc="antenna WGS-84 latitude [deg]")
    longitude: str = setting("RTK_LONGITUDE.Longitude", doc="antenna WGS-84 longitude [deg]")
    altitude: str = setting("RTK_HEADING.Altitude", doc="antenna ellipsoidal height [m] ('' = origin height)")
    heading: str = setting("RTK_HEADING.Heading", doc="GNSS heading [deg], 0 = north, clockwise")
    fix_quality: str = setting("RTK_HEADING.FixQuality", doc="GNSS fix quality code (NMEA GGA) ('' = none)")
    driver_engage: str = setting(
        "VEHICLE_STATUS.DriverEngage", doc="the car's engage switch, 1 = on ('' = none: car mode cannot engage)"
    )
    vehicle_ready: str = setting("VEHICLE_STATUS.DbwReady", doc="1 = drive-by-wire ready ('' = not provided)")
    # bridge -> car
    cmd_front_wheel_angle: str = setting("CONTROL_CMD.FrontWheelAngle", doc="steering request")
    cmd_acceleration: str = setting("CONTROL_CMD.Acceleration", doc="acceleration request [m/s^2]")
    cmd_enable: str = setting("CONTROL_CMD.Enable", doc="1 = car follows the command ('' = none)")
    cmd_brake_request: str = setting("CONTROL_CMD.BrakeRequest", doc="1 = controlled stop requested ('' = none)")
    heartbeat_state: str = setting("HEARTBEAT.State", doc="controller state code ('' = no heartbeat)")
    # end-to-end protection
    counters: tuple[str, ...] = setting(
        (
            "CONTROL_CMD.Counter",
            "HEARTBEAT.Counter",
            "VEHICLE_STATE.Counter",
            "VEHICLE_STATUS.Counter",
            "RTK_LATITUDE.Counter",
            "RTK_LONGITUDE.Counter",
            "RTK_HEADING.Counter",
        ),
        doc="rolling counter signal of each protected message",
    )
    checksums: tuple[str, ...] = setting(
        (
            "CONTROL_CMD.Checksum",
            "HEARTBEAT.Checksum",
            "VEHICLE_STATE.Checksum",
            "VEHICLE_STATUS.Checksum",
            "RTK_LATITUDE.Checksum",
            "RTK_LONGITUDE.Checksum",
            "RTK_HEADING.Checksum",
        ),
        doc="checksum signal (8 bit, byte aligned) of each protected message",
    )
    checksum_algorithm: Literal["crc8_j1850_id", "crc8_j1850", "sum_xor", "none"] = setting(
        "crc8_j1850_id",
        doc="crc8_j1850_id (CRC-8 SAE J1850 over the CAN id and the payload, AUTOSAR E2E "
        "profile 1 style), crc8_j1850 (payload only) or sum_xor (byte sum XOR 0xFF)",
    )
    max_counter_delta: int = setting(2, ge=1, le=8, doc="largest accepted counter step (2 = one lost frame)")
    timeout_factor: float = setting(
        5.0, ge=1.5, le=50.0, doc="invalid after this many cycle times without a good frame"
    )
    default_cycle_time_s: float = setting(
        0.1, gt=0.0, le=10.0, doc="cycle time of a message without GenMsgCycleTime [s]"
    )
    # units and geometry at the CAN edge
    speed_unit: Literal["m/s", "km/h"] = setting("km/h", doc="unit of the speed signal")
    yaw_rate_unit: Literal["rad/s", "deg/s"] = setting("deg/s", doc="unit of the yaw-rate signal")
    steering_wheel_angle_unit: Literal["rad", "deg"] = setting("deg", doc="unit of the steering-wheel angle")
    cmd_angle_unit: Literal["rad", "deg"] = setting("rad", doc="unit of the steering request")
    cmd_angle_is_steering_wheel: bool = setting(
        False, doc="the car takes a steering-WHEEL angle request (front-wheel angle x steering_ratio)"
    )
    steering_ratio: float = setting(15.0, gt=1.0, le=40.0, doc="steering-wheel angle / front-wheel angle [-]")


#: quantity -> (unit setting or None for unconverted, optional)
QUANTITIES: Mapping[str, tuple[str | None, bool]] = MappingProxyType(
    {
        "speed": ("speed_unit", False),
        "yaw_rate": ("yaw_rate_unit", False),
        "steering_wheel_angle": ("steering_wheel_angle_unit", False),
        "latitude": (None, False),
        "longitude": (None, False),
        "altitude": (None, True),
        "heading": (None, False),
        "fix_quality": (None, True),
        "driver_engage": (None, True),
        "vehicle_ready": (None, True),
        "cmd_front_wheel_angle": ("cmd_angle_unit", False),
        "cmd_acceleration": (None, False),
        "cmd_enable": (None, True),
        "cmd_brake_request": (None, True),
        "heartbeat_state": (None, True),
    }
)
#: the quantities the car sends (the bridge receives) and those the bridge sends
VEHICLE_QUANTITIES = (
    "speed",
    "yaw_rate",
    "steering_wheel_angle",
    "latitude",
    "longitude",
    "altitude",
    "heading",
    "fix_quality",
    "driver_engage",
    "vehicle_ready",
)
COMMAND_QUANTITIES = ("cmd_front_wheel_angle", "cmd_acceleration", "cmd_enable", "cmd_brake_request", "heartbeat_state")


class CanConfigError(ValueError):
    """The mapping does not fit the DBC (unknown message/signal, unusable checksum signal, ...)."""


class CanEncodeError(ValueError):
    """A value cannot be encoded (non-finite, unknown quantity for the message)."""


def create_bus(settings: CanBusSettings) -> can.BusABC:
    """Open the bus the settings describe (own frames are never received back)."""
    return can.Bus(
        interface=settings.interface, channel=settings.channel, bitrate=settings.bitrate, receive_own_messages=False
    )


class CanBusUnavailable(RuntimeError):
    """The bus cannot be opened; the message is one line naming interface, channel and the cause."""


def open_failure(settings: CanBusSettings, exc: BaseException) -> str:
    """One line saying which bus could not be opened and why (no traceback), with a hint for socketcan."""
    cause = getattr(exc, "strerror", None) or str(exc) or type(exc).__name__
    text = f"CAN bus cannot be opened: interface {settings.interface!r} channel {settings.channel!r}: {cause}"
    if settings.interface == "socketcan":
        text += (
            f" (is the device up? `ip link show {settings.channel}`; a car's bus: `sudo ip link set "
            f"{settings.channel} up type can bitrate {settings.bitrate}`)"
        )
    return text


def open_bus(settings: CanBusSettings, factory: Callable[[CanBusSettings], can.BusABC] = create_bus) -> can.BusABC:
    """Open the bus or raise :class:`CanBusUnavailable` with :func:`open_failure`'s line."""
    try:
        return factory(settings)
    except Exception as exc:  # noqa: BLE001 - python-can raises OSError, CanError, ValueError, ImportError ...
        raise CanBusUnavailable(open_failure(settings, exc)) from None


# ------------------------------------------------------------------------------- error frames, bus state

# Error class bits of a SocketCAN error frame (the frame's identifier; linux/can/error.h) and their names.
ERROR_CLASSES: Mapping[int, str] = MappingProxyType(
    {
        0x001: "tx_timeout",
        0x002: "lost_arbitration",
        0x004: "controller",
        0x008: "protocol",
        0x010: "transceiver",
        0x020: "no_ack",
        0x040: "bus_off",
        0x080: "bus_error",
        0x100: "restarted",
        0x200: "error_counter",
    }
)
# data[1] of a controller error (CAN_ERR_CRTL_*)
CONTROLLER_ERRORS: Mapping[int, str] = MappingProxyType(
    {
        0x01: "rx_overflow",
        0x02: "tx_overflow",
        0x04: "rx_warning",
        0x08: "tx_warning",
        0x10: "rx_passive",
        0x20: "tx_passive",
        0x40: "back_to_active",
    }
)
#: controller states (ISO 11898-1 fault confinement), in order of severity
BUS_STATES = ("ERROR_ACTIVE", "ERROR_WARNING", "ERROR_PASSIVE", "BUS_OFF")


@dataclass(frozen=True)
class ErrorFrame:
    """A decoded error frame: its error classes (controller details as ``controller.<what>``), the controller
    state it reports (None when it says nothing about the state) and the error counters it carries."""

    kinds: tuple[str, ...]
    state: str | None
    tx_errors: int | None = None
    rx_errors: int | None = None

    def describe(self) -> str:
        counters = "" if self.tx_errors is None else f" (TEC {self.tx_errors}, REC {self.rx_errors})"
        return f"error frame: {', '.join(self.kinds) or 'no class bits'}{counters}"


def decode_error_frame(frame: can.Message) -> ErrorFrame:
    """Decode a SocketCAN error frame (``is_error_frame``; classes in the identifier, details in the data).

    The state: bus-off on ``bus_off``; error passive / warning from the controller flags or, with
    ``error_counter``, from the counters (>= 128 passive, >= 96 warning); error active on ``restarted`` or the
    controller's ``back_to_active``. Never raises: a short payload reads as zeros."""
    cls = int(frame.arbitration_id)
    data = bytes(frame.data or b"").ljust(8, b"\0")
    kinds = [name for bit, name in ERROR_CLASSES.items() if cls & bit]
    ctrl = data[1] if cls & 0x004 else 0
    kinds += [f"controller.{name}" for bit, name in CONTROLLER_ERRORS.items() if ctrl & bit]
    tec, rec = (data[6], data[7]) if cls & 0x200 else (None, None)
    state = None
    if cls & 0x040:
        state = "BUS_OFF"
    elif ctrl & 0x30 or (tec is not None and max(tec, rec) >= 128):
        state = "ERROR_PASSIVE"
    elif ctrl & 0x0C or (tec is not None and max(tec, rec) >= 96):
        state = "ERROR_WARNING"
    elif cls & 0x100 or ctrl & 0x40 or tec is not None:
        state = "ERROR_ACTIVE"
    return ErrorFrame(tuple(kinds), state, tec, rec)


class BusHealth:
    """The bus's fault-confinement state from its error frames and python-can's ``bus.state``, with counts.

    ``state`` starts ERROR_ACTIVE; every error frame that reports a state moves it there (and counts the
    transition in ``stats["entered.<STATE>"]``). ``interface_state`` is python-can's ``BusState`` name as the
    interface reports it (ACTIVE where the interface does not know better; ERROR counts as bus-off).
    Not thread-safe (its owner locks)."""

    def __init__(self) -> None:
        self.state = "ERROR_ACTIVE"
        self.interface_state = "ACTIVE"
        self.stats: Counter[str] = Counter()
        self.last_error: str | None = None
        self.tx_errors: int | None = None
        self.rx_errors: int | None = None

    def on_error_frame(self, frame: can.Message) -> ErrorFrame:
        ef = decode_error_frame(frame)
        self.stats["error_frames"] += 1
        for k in ef.kinds:
            self.stats[f"error.{k}"] += 1
        if ef.tx_errors is not None:
            self.tx_errors, self.rx_errors = ef.tx_errors, ef.rx_errors
        if ef.state is not None and ef.state != self.state:
            self.state = ef.state
            self.stats[f"entered.{ef.state}"] += 1
        self.last_error = ef.describe()
        return ef

    def on_interface_state(self, state: object) -> None:
        name = getattr(state, "name", None)
        if isinstance(name, str):
            self.interface_state = name

    @property
    def effective_state(self) -> str:
        """The worse of the error-frame state and the interface's (python-can ERROR = bus-off)."""
        return "BUS_OFF" if self.interface_state == "ERROR" else self.state


# ------------------------------------------------------------------------------------------- checksums


def crc8_j1850(data: bytes, data_id: int | None = None) -> int:
    """CRC-8 SAE J1850 (poly 0x1D, init 0xFF, no reflection, xor-out 0xFF; check('123456789') = 0x4B), by
    ``crccheck``. With ``data_id`` (the CAN identifier) its low and high byte come first (AUTOSAR E2E profile 1,
    data ID mode both)."""
    prefix = b"" if data_id is None else bytes((data_id & 0xFF, (data_id >> 8) & 0xFF))
    return Crc8SaeJ1850.calc(prefix + bytes(data))


def sum_xor(data: bytes, data_id: int | None = None) -> int:
    """Sum of the bytes mod 256, XOR 0xFF (``data_id`` is not used)."""
    return (sum(data) & 0xFF) ^ 0xFF


#: algorithm -> (checksum(data, data_id), whether the CAN id is the data ID)
CHECKSUMS: Mapping[str, tuple[Callable[[bytes, int | None], int], bool] | None] = MappingProxyType(
    {"crc8_j1850_id": (crc8_j1850, True), "crc8_j1850": (crc8_j1850, False), "sum_xor": (sum_xor, False), "none": None}
)


# --------------------------------------------------------------------------------------------- codec


class SignalRef(NamedTuple):
    message: str
    signal: str


def parse_ref(text: str, key: str) -> SignalRef | None:
    if not text:
        return None
    msg, sep, sig = text.partition(".")
    if not sep or not msg or not sig:
        raise CanConfigError(f"{key}: expected 'MESSAGE.Signal', got {text!r}")
    return SignalRef(msg, sig)


@dataclass(frozen=True)
class DecodeResult:
    """One received frame. ``error`` is None for a good frame; ``kind`` classifies it.

    kind: ``ok``, ``unknown_id``, ``malformed`` (error/remote frame), ``dlc``, ``checksum``, ``decode``,
    ``range``. ``quantities`` are SI (see module doc) and only filled for a good frame.
    """

    message: str | None
    frame_id: int
    kind: str
    error: str | None = None
    signals: Mapping[str, float] = field(default_factory=dict)
    quantities: Mapping[str, float] = field(default_factory=dict)
    counter: int | None = None

    @property
    def ok(self) -> bool:
        return self.error is None


class _E2E(NamedTuple):
    counter: str | None
    counter_modulus: int
    checksum: str | None
    checksum_byte: int | None


class VehicleCanCodec:
    """Encode/decode the mapped messages with cantools; rolling counters and checksums included.

    One instance per sender: it keeps the transmit counter of every message. Decoding is stateless (counter
    continuity is judged by :class:`MessageValidity`).
    """

    def __init__(self, mapping: CanMapping = CanMapping(), dbc_path: str | Path | None = None) -> None:
        self.mapping = mapping
        path = Path(dbc_path) if dbc_path is not None else resolve_config(mapping.dbc_file)
        try:
            self.db = cantools.database.load_file(str(path), strict=True)
        except Exception as exc:  # noqa: BLE001 - cantools raises many types; all mean "bad DBC"
            raise CanConfigError(f"{path}: cannot load the DBC: {exc}") from exc
        self.dbc_path = path
        self._checksum_fn = CHECKSUMS[mapping.checksum_algorithm]
        self.refs: dict[str, SignalRef] = {}
        for q, (_, optional) in QUANTITIES.items():
            ref = parse_ref(getattr(mapping, q), q)
            if ref is None:
                if not optional:
                    raise CanConfigError(f"{q}: required, but mapped to ''")
                continue
            self._signal(ref, q)
            self.refs[q] = ref
        self._e2e: dict[str, _E2E] = {}
        counters = self._per_message(mapping.counters, "counters")
        checksums = self._per_message(mapping.checksums, "checksums")
        for name in {r.message for r in self.refs.values()} | set(counters) | set(checksums):
            cnt, csum, byte = counters.get(name), checksums.get(name), None
            modulus = 0
            if cnt is not None:
                modulus = 1 << self._signal(SignalRef(name, cnt), "counters").length
            if csum is not None:
                sig = self._signal(SignalRef(name, csum), "checksums")
                aligned = sig.start % 8 == (0 if sig.byte_order == "little_endian" else 7)
                if sig.length != 8 or not aligned:
                    raise CanConfigError(f"checksums: {name}.{csum} must be an 8-bit byte-aligned signal")
                byte = sig.start // 8
            self._e2e[name] = _E2E(cnt, modulus, csum if self._checksum_fn else None, byte)
        self._tx_counter: dict[str, int] = {}
        self._by_id = {(m.frame_id, bool(m.is_extended_frame)): m for m in self.db.messages}

    # -- look-ups

    def _signal(self, ref: SignalRef, key: str):
        try:
            msg = self.db.get_message_by_name(ref.message)
        except KeyError:
            raise CanConfigError(f"{key}: message {ref.message!r} is not in {self.dbc_path}") from None
        try:
            return msg.get_signal_by_name(ref.signal)
        except KeyError:
            raise CanConfigError(f"{key}: signal {ref.signal!r} is not in message {ref.message}") from None

    def _per_message(self, refs: tuple[str, ...], key: str) -> dict[str, str]:
        out = {}
        for text in refs:
            ref = parse_ref(text, key)
            if ref is not None:
                self._signal(ref, key)
                out[ref.message] = ref.signal
        return out

    def message_of(self, quantity: str) -> str | None:
        """DBC message carrying the quantity (None if the car does not provide it)."""
        ref = self.refs.get(quantity)
        return ref.message if ref else None

    def messages_for(self, quantities: Iterable[str]) -> tuple[str, ...]:
        """Messages carrying any of the quantities, in DBC order."""
        names = {self.refs[q].message for q in quantities if q in self.refs}
        return tuple(m.name for m in self.db.messages if m.name in names)

    @property
    def vehicle_messages(self) -> tuple[str, ...]:
        """Messages the car sends and the bridge receives."""
        return self.messages_for(VEHICLE_QUANTITIES)

    @property
    def command_messages(self) -> tuple[str, ...]:
        """Messages the bridge sends and the car receives."""
        return self.messages_for(COMMAND_QUANTITIES)

    def cycle_time_s(self, message: str) -> float:
        ct = self.db.get_message_by_name(message).cycle_time
        return ct / 1000.0 if ct else self.mapping.default_cycle_time_s

    def counter_modulus(self, message: str) -> int:
        e = self._e2e.get(message)
        return e.counter_modulus if e else 0

    # -- unit conversion

    def _factor(self, quantity: str) -> float:
        unit_key = QUANTITIES[quantity][0]
        f = UNIT_TO_SI[getattr(self.mapping, unit_key)] if unit_key else 1.0
        if quantity == "cmd_front_wheel_angle" and self.mapping.cmd_angle_is_steering_wheel:
            f /= self.mapping.steering_ratio
        return f

    def to_si(self, quantity: str, can_value: float) -> float:
        return float(can_value) * self._factor(quantity)

    def from_si(self, quantity: str, si_value: float) -> float:
        return float(si_value) / self._factor(quantity)

    # -- encode

    def encode(self, message: str, quantities: Mapping[str, float], counter: int | None = None) -> can.Message:
        """One frame of ``message`` from SI ``quantities`` (only those it carries; others 0 or their minimum).

        Values are clipped to the DBC range (a heading is wrapped to [0, 360) first). Counter: the next one of
        this codec unless given; the checksum is computed last.

        Raises:
            CanEncodeError: a non-finite value or a quantity that the message does not carry.
        """
        signals = {}
        for q, v in quantities.items():
            ref = self.refs.get(q)
            if ref is None or ref.message != message:
                raise CanEncodeError(f"{message} does not carry {q!r}")
            v = float(v)
            if not math.isfinite(v):
                raise CanEncodeError(f"{q} = {v} is not finite")
            if q == "heading":
                v %= 360.0
            signals[ref.signal] = self.from_si(q, v)
        return self.encode_signals(message, signals, counter)

    def encode_signals(self, message: str, signals: Mapping[str, float], counter: int | None = None) -> can.Message:
        """One frame from DBC-unit signal values (clipped to range); counter and checksum filled in."""
        msg = self.db.get_message_by_name(message)
        e2e = self._e2e.get(message)
        values = {}
        for sig in msg.signals:
            v = float(signals.get(sig.name, 0.0))
            lo = sig.minimum if sig.minimum is not None else -math.inf
            hi = sig.maximum if sig.maximum is not None else math.inf
            values[sig.name] = min(max(v, lo), hi)
        if e2e and e2e.counter:
            if counter is None:
                counter = self._tx_counter.get(message, -1) + 1
            counter %= e2e.counter_modulus
            self._tx_counter[message] = counter
            values[e2e.counter] = counter
        if e2e and e2e.checksum:
            values[e2e.checksum] = 0
        data = bytearray(msg.encode(values, scaling=True, strict=True))
        if e2e and e2e.checksum:
            data[e2e.checksum_byte] = self._checksum(data, e2e.checksum_byte, msg.frame_id)
        return can.Message(
            arbitration_id=msg.frame_id, is_extended_id=bool(msg.is_extended_frame), data=data, dlc=len(data)
        )

    def _checksum(self, data: bytes | bytearray, skip: int, frame_id: int) -> int:
        fn, with_id = self._checksum_fn
        return fn(bytes(data[:skip]) + bytes(data[skip + 1 :]), frame_id if with_id else None)

    def encode_control(
        self, front_wheel_angle: float, acceleration: float, enable: bool, brake_request: bool = False
    ) -> can.Message:
        q = {"cmd_front_wheel_angle": front_wheel_angle, "cmd_acceleration": acceleration}
        for name, v in (("cmd_enable", enable), ("cmd_brake_request", brake_request)):
            if name in self.refs:
                q[name] = float(bool(v))
        return self.encode(self.refs["cmd_front_wheel_angle"].message, q)

    def encode_heartbeat(self, state: int) -> can.Message | None:
        if "heartbeat_state" not in self.refs:
            return None
        return self.encode(self.refs["heartbeat_state"].message, {"heartbeat_state": float(state)})

    # -- decode

    def decode(self, frame: can.Message) -> DecodeResult:
        """Classify and decode one frame; never raises."""
        fid = int(getattr(frame, "arbitration_id", -1))
        try:
            if frame.is_error_frame or frame.is_remote_frame:
                return DecodeResult(None, fid, "malformed", "error or remote frame")
            msg = self._by_id.get((fid, bool(frame.is_extended_id)))
            if msg is None:
                return DecodeResult(None, fid, "unknown_id", f"unknown CAN id 0x{fid:X}")
            data = bytes(frame.data or b"")
            if len(data) != msg.length:
                return DecodeResult(msg.name, fid, "dlc", f"{msg.name}: DLC {len(data)}, expected {msg.length}")
            e2e = self._e2e.get(msg.name)
            if e2e and e2e.checksum:
                want = self._checksum(data, e2e.checksum_byte, msg.frame_id)
                if data[e2e.checksum_byte] != want:
                    return DecodeResult(
                        msg.name,
                        fid,
                        "checksum",
                        f"{msg.name}: checksum 0x{data[e2e.checksum_byte]:02X}, expected 0x{want:02X}",
                    )
            try:
                sig = msg.decode(data, decode_choices=False, scaling=True)
            except Exception as exc:  # noqa: BLE001 - any decoder error is a bad frame
                return DecodeResult(msg.name, fid, "decode", f"{msg.name}: cannot decode: {exc}")
            for s in msg.signals:
                v = float(sig[s.name])
                lo, hi = s.minimum, s.maximum
                tol = 0.5 * abs(s.scale)
                if not math.isfinite(v) or (lo is not None and v < lo - tol) or (hi is not None and v > hi + tol):
                    return DecodeResult(msg.name, fid, "range", f"{msg.name}.{s.name} = {v:g} outside [{lo}, {hi}]")
            quantities = {q: self.to_si(q, sig[r.signal]) for q, r in self.refs.items() if r.message == msg.name}
            counter = int(sig[e2e.counter]) if e2e and e2e.counter else None
            return DecodeResult(
                msg.name, fid, "ok", None, MappingProxyType(dict(sig)), MappingProxyType(quantities), counter
            )
        except Exception as exc:  # noqa: BLE001 - a frame object we do not understand at all
            return DecodeResult(None, fid, "malformed", f"malformed frame: {exc}")


# ------------------------------------------------------------------------------------------ validity


@dataclass(frozen=True)
class ValidityStatus:
    valid: bool
    reason: str
    age_s: float  # since the last good frame (inf if none)


class MessageValidity:
    """Validity of one message: last good frame within ``timeout_factor`` x cycle time, counter continuity,
    checksum/DLC/range of the latest frame. Not thread-safe (the receiver locks)."""

    def __init__(
        self,
        name: str,
        cycle_time_s: float,
        timeout_factor: float = 5.0,
        counter_modulus: int = 0,
        max_counter_delta: int = 2,
    ) -> None:
        self.name = name
        self.cycle_time_s = cycle_time_s
        self.timeout_s = timeout_factor * cycle_time_s
        self.counter_modulus = counter_modulus
        self.max_counter_delta = max_counter_delta
        self.received = 0
        self.accepted = 0
        self.errors: Counter[str] = Counter()
        self.last_error: str | None = None
        self.last_rx: float | None = None
        self.last_good: float | None = None
        self._bad: str | None = None
        self._last_counter: int | None = None

    def on_frame(self, now: float, result: DecodeResult) -> bool:
        """Record a frame of this message; True if its values may be used (see the module doc's freshness rule)."""
        self.received += 1
        self.last_rx = now
        reason = result.error
        kind = result.kind
        if reason is None and self.counter_modulus and result.counter is not None:
            kind, reason = self._check_counter(now, result.counter)
        if reason is not None:
            self.errors[kind] += 1
            self.last_error = self._bad = reason
            return False
        self.accepted += 1
        self.last_good = now
        self._bad = None
        return True

    def _check_counter(self, now: float, counter: int) -> tuple[str, str | None]:
        last = self._last_counter
        if last is None:
            self._last_counter = counter
            return "ok", None
        step = (counter - last) % self.counter_modulus
        if 1 <= step <= self.max_counter_delta:
            self._last_counter = counter
            return "ok", None
        if self.last_good is None or now - self.last_good > self.timeout_s:
            self._last_counter = counter
            return "counter_resync", f"{self.name}: counter {counter} after a timeout: re-synchronising"
        if step == 0:
            return "counter_repeated", f"{self.name}: counter repeated ({counter}): a replayed frame?"
        if step > self.counter_modulus // 2:
            return "counter_went_back", f"{self.name}: counter went back {last} -> {counter}: a replayed frame?"
        self._last_counter = counter
        return "counter_jumped", f"{self.name}: counter jumped {last} -> {counter}"

    def status(self, now: float) -> ValidityStatus:
        if self.last_good is None:
            return ValidityStatus(False, self._bad or f"{self.name}: never received", math.inf)
        age = max(0.0, now - self.last_good)
        if self._bad is not None:
            return ValidityStatus(False, self._bad, age)
        if age > self.timeout_s:
            return ValidityStatus(
                False, f"{self.name}: timeout, no good frame for {age:.3f} s (limit {self.timeout_s:.3f} s)", age
            )
        return ValidityStatus(True, "ok", age)


@dataclass(frozen=True)
class CanSnapshot:
    """The receiver's latest state at ``now``: SI quantities, their receive stamps, per-message validity."""

    now: float
    quantities: Mapping[str, float]
    stamps: Mapping[str, float]
    validity: Mapping[str, ValidityStatus]
    quantity_message: Mapping[str, str]
    stats: Mapping[str, int]
    last_error: str | None = None
    counters: Mapping[str, int] = field(default_factory=dict)  # message -> counter of its last accepted frame
    bus_state: str = "ERROR_ACTIVE"  # one of BUS_STATES (:class:`BusHealth`)

    def status_of(self, quantity: str) -> ValidityStatus:
        msg = self.quantity_message.get(quantity)
        if msg is None:
            return ValidityStatus(False, f"{quantity}: not mapped", math.inf)
        st = self.validity.get(msg)
        if st is None:
            return ValidityStatus(False, f"{msg}: not received by this receiver", math.inf)
        return st


class FrameTracker:
    """Latest values + validity of a set of messages, fed frame by frame (thread-safe; no bus)."""

    def __init__(self, codec: VehicleCanCodec, messages: Iterable[str]) -> None:
        m = codec.mapping
        self.codec = codec
        self.messages = tuple(messages)
        self.validity = {
            n: MessageValidity(
                n, codec.cycle_time_s(n), m.timeout_factor, codec.counter_modulus(n), m.max_counter_delta
            )
            for n in self.messages
        }
        self._q_msg = {q: r.message for q, r in codec.refs.items() if r.message in self.validity}
        self._values: dict[str, float] = {}
        self._stamps: dict[str, float] = {}
        self._counters: dict[str, int] = {}
        self.stats: Counter[str] = Counter()
        self.last_error: str | None = None
        self.health = BusHealth()
        self.lock = threading.Lock()

    def handle(self, frame: can.Message, now: float) -> DecodeResult | None:
        """Decode and record one frame; returns the result (None for frames of other known messages).

        An error frame (kind ``error_frame``) goes to :attr:`health`, which decodes the bus state from it."""
        if getattr(frame, "is_error_frame", False):
            with self.lock:
                self.stats["frames"] += 1
                ef = self.health.on_error_frame(frame)
                self.last_error = ef.describe()
            return DecodeResult(None, int(frame.arbitration_id), "error_frame", ef.describe())
        res = self.codec.decode(frame)
        with self.lock:
            self.stats["frames"] += 1
            if res.message is None:
                self.stats[res.kind] += 1
                self.last_error = res.error
                return res
            val = self.validity.get(res.message)
            if val is None:
                self.stats["ignored"] += 1
                return None
            if val.on_frame(now, res):
                self.stats["accepted"] += 1
                for q, v in res.quantities.items():
                    self._values[q] = v
                    self._stamps[q] = now
                if res.counter is not None:
                    self._counters[res.message] = res.counter
            else:
                self.stats["rejected"] += 1
                self.last_error = val.last_error
            return res

    def on_interface_state(self, state: object) -> None:
        """Record python-can's ``bus.state`` (polled by the owner of the bus)."""
        with self.lock:
            self.health.on_interface_state(state)

    def snapshot(
        self, now: float, extra_stats: Mapping[str, int] | None = None, last_error: str | None = None
    ) -> CanSnapshot:
        with self.lock:
            stats = dict(self.stats)
            stats.update(self.health.stats)
            if extra_stats:
                stats.update(extra_stats)
            for v in self.validity.values():
                for kind, n in v.errors.items():
                    stats[f"{v.name}.{kind}"] = n
            return CanSnapshot(
                now,
                MappingProxyType(dict(self._values)),
                MappingProxyType(dict(self._stamps)),
                MappingProxyType({n: v.status(now) for n, v in self.validity.items()}),
                MappingProxyType(dict(self._q_msg)),
                MappingProxyType(stats),
                last_error or self.last_error,
                MappingProxyType(dict(self._counters)),
                self.health.effective_state,
            )


#: diagnostic levels (diagnostic_msgs/DiagnosticStatus: OK, WARN, ERROR)
OK, WARN, ERROR = 0, 1, 2
_FRAME_REJECTS = ("unknown_id", "malformed", "internal_error")


def can_report(snap: CanSnapshot, tx: Mapping[str, int]) -> tuple[int, str, dict[str, str]]:
    """Level, message and key/values of the CAN bus for ``/diagnostics`` from a receiver snapshot and the
    sender's statistics (:meth:`CanSender.snapshot_stats`).

    Keys: ``bus_state`` (one of :data:`BUS_STATES`; python-can's ``BusState.ERROR`` reads as BUS_OFF),
    ``frames_rx``, ``accepted``, ``rejected``, ``ignored`` (frames of messages this receiver does not track,
    e.g. our own commands), ``error_frames``, ``reject.<MESSAGE>.<reason>`` and
    ``reject.<kind>`` (refused frames by message and reason), ``error.<class>`` (error frames by class),
    ``entered.<STATE>`` (state changes), ``rx.*`` / ``tx.*`` bus opens, reopens and errors, ``frames_tx``,
    ``send_errors``, ``tx_dropped``, ``producer_errors``, ``sent.<id>`` and ``last_error``.
    Level: ERROR when bus-off or a bus is not open, WARN when error passive or warning, else OK."""
    st = snap.stats
    kv: dict[str, str] = {"bus_state": snap.bus_state}
    for key in ("frames", "accepted", "rejected", "ignored", "error_frames"):
        kv["frames_rx" if key == "frames" else key] = str(st.get(key, 0))
    for k in sorted(st):
        n = st[k]
        if k.startswith(("error.", "entered.")):
            kv[k] = str(n)
        elif k in _FRAME_REJECTS or ("." in k and k.split(".", 1)[0] in snap.validity):
            kv[f"reject.{k}"] = str(n)
    for side, src, prefix in (("rx", st, "bus_"), ("tx", tx, "tx_bus_")):
        for what in ("opens", "reopens", "errors", "open"):
            if prefix + what in src:
                kv[f"{side}.bus_{what}"] = str(src[prefix + what])
    kv["frames_tx"] = str(tx.get("sent", 0))
    kv["send_errors"] = str(tx.get("send_errors", 0))
    kv["tx_dropped"] = str(tx.get("dropped", 0))
    kv["producer_errors"] = str(tx.get("producer_errors", 0))
    for k in sorted(tx):
        if k.startswith("sent."):
            kv[k] = str(tx[k])
    if snap.last_error:
        kv["last_error"] = snap.last_error
    closed = [side for side in ("rx", "tx") if kv.get(f"{side}.bus_open") == "0"]
    if snap.bus_state == "BUS_OFF" or closed:
        what = "bus-off" if snap.bus_state == "BUS_OFF" else f"{' and '.join(closed)} bus not open, reopening"
        return ERROR, f"CAN {what}", kv
    if snap.bus_state in ("ERROR_PASSIVE", "ERROR_WARNING"):
        return WARN, f"CAN {snap.bus_state.lower().replace('_', ' ')}", kv
    return OK, "ok", kv


# ------------------------------------------------------------------------------------ supervised bus


class SupervisedBus:
    """A python-can bus that is (re)opened on demand with exponential backoff after any failure."""

    def __init__(
        self,
        settings: CanBusSettings,
        stop: threading.Event,
        factory: Callable[[CanBusSettings], can.BusABC] = create_bus,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.settings = settings
        self.factory = factory
        self.clock = clock
        self.stop_event = stop
        self.bus: can.BusABC | None = None
        self.backoff = settings.reopen_backoff_s
        self._next_open = -math.inf
        self.opens = 0
        self.errors = 0
        self.last_error: str | None = None

    def get(self) -> can.BusABC | None:
        """The open bus, or None after waiting (at most the receive timeout) for the next reopen attempt."""
        if self.bus is not None:
            return self.bus
        wait = self._next_open - self.clock()
        if wait > 0:
            self.stop_event.wait(min(wait, self.settings.receive_timeout_s))
            return None
        try:
            self.bus = self.factory(self.settings)
            self.opens += 1
        except Exception as exc:  # noqa: BLE001 - any open failure: retry later
            self.fail(exc, "open")
        return self.bus

    def open_or_raise(self) -> can.BusABC:
        """Open the bus now; :class:`CanBusUnavailable` (one line naming interface and channel) if it cannot be."""
        if self.bus is None:
            self.bus = open_bus(self.settings, self.factory)
            self.opens += 1
        return self.bus

    def ok(self) -> None:
        """An operation succeeded: the next failure starts the backoff from the beginning."""
        self.backoff = self.settings.reopen_backoff_s

    def fail(self, exc: BaseException, what: str) -> None:
        self.errors += 1
        self.last_error = f"{what}: {type(exc).__name__}: {exc}"
        self.close()
        self._next_open = self.clock() + self.backoff
        self.backoff = min(2.0 * self.backoff, self.settings.reopen_backoff_max_s)

    def close(self) -> None:
        bus, self.bus = self.bus, None
        if bus is not None:
            try:
                bus.shutdown()
            except Exception:  # noqa: BLE001 - closing a broken bus may fail too
                pass

    @property
    def reopens(self) -> int:
        return max(0, self.opens - 1)


class _Worker:
    """Start/stop of a daemon thread running ``self._run`` with a stop event."""

    name = "can-worker"

    def __init__(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self):
        if self._thread is not None and self._thread.is_alive():
            return self
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return self

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def _run(self) -> None:  # pragma: no cover - overridden
        raise NotImplementedError


class CanReceiver(_Worker):
    """Receive thread: decodes frames of ``messages`` (default: the messages the car sends) into the latest
    values + validity. Survives bus errors and bad frames; reopens the bus with backoff."""

    name = "can-rx"

    #: how often python-can's ``bus.state`` is read [s]
    state_poll_s = 1.0

    def __init__(
        self,
        bus_settings: CanBusSettings,
        codec: VehicleCanCodec,
        messages: Iterable[str] | None = None,
        clock: Callable[[], float] = time.monotonic,
        bus_factory: Callable[[CanBusSettings], can.BusABC] = create_bus,
    ) -> None:
        super().__init__()
        self.clock = clock
        self.tracker = FrameTracker(codec, codec.vehicle_messages if messages is None else messages)
        self.bus = SupervisedBus(bus_settings, self._stop, bus_factory, clock)

    def open(self) -> "CanReceiver":
        """Open the bus before the thread starts: :class:`CanBusUnavailable` if it cannot be opened."""
        self.bus.open_or_raise()
        return self

    def _run(self) -> None:
        polled = -math.inf
        try:
            while not self._stop.is_set():
                bus = self.bus.get()
                if bus is None:
                    continue
                if self.clock() - polled >= self.state_poll_s:
                    polled = self.clock()
                    poll_interface_state(bus, self.tracker)
                try:
                    frame = bus.recv(timeout=self.bus.settings.receive_timeout_s)
                except Exception as exc:  # noqa: BLE001 - CanError, OSError, or a driver's own error
                    self.bus.fail(exc, "recv")
                    continue
                self.bus.ok()
                if frame is None:
                    continue
                try:
                    self.tracker.handle(frame, self.clock())
                except Exception as exc:  # noqa: BLE001 - never let one frame end the loop
                    with self.tracker.lock:
                        self.tracker.stats["internal_error"] += 1
                        self.tracker.last_error = f"frame handling: {exc!r}"
        finally:
            self.bus.close()

    def snapshot(self, now: float | None = None) -> CanSnapshot:
        b = self.bus
        return self.tracker.snapshot(
            self.clock() if now is None else now,
            {
                "bus_errors": b.errors,
                "bus_opens": b.opens,
                "bus_reopens": b.reopens,
                "bus_open": int(b.bus is not None),
            },
            b.last_error if b.bus is None else None,
        )


def poll_interface_state(bus: can.BusABC, tracker: FrameTracker) -> None:
    """Give ``tracker`` python-can's ``bus.state`` (interfaces without it read ACTIVE; a failing read is skipped)."""
    try:
        state = bus.state
    except Exception:  # noqa: BLE001 - NotImplementedError or a driver error: nothing to report
        return
    tracker.on_interface_state(state)


@dataclass(frozen=True)
class PeriodicJob:
    """``make(now)`` returns the frames to send every ``period_s``."""

    name: str
    period_s: float
    make: Callable[[float], Iterable[can.Message]]


class CanSender(_Worker):
    """Send thread: periodic jobs and frames handed over with :meth:`submit` (sent at once, in order).

    Survives bus errors (reopens the bus with exponential backoff; frames submitted while the bus is down are
    dropped and counted, as a car's receiver would judge them stale anyway) and producer errors. ``stats``:
    ``sent``, ``send_errors``, ``producer_errors``, ``submitted``, ``dropped``, ``sent.<message id hex>``."""

    name = "can-tx"
    #: frames waiting for the thread at most; older ones are dropped first
    max_queue = 64

    def __init__(
        self,
        bus_settings: CanBusSettings,
        jobs: Iterable[PeriodicJob] = (),
        clock: Callable[[], float] = time.monotonic,
        bus_factory: Callable[[CanBusSettings], can.BusABC] = create_bus,
    ) -> None:
        super().__init__()
        self.jobs = tuple(jobs)
        if any(not (j.period_s > 0) for j in self.jobs):
            raise ValueError("every job needs a period > 0")
        self.clock = clock
        self.bus = SupervisedBus(bus_settings, self._stop, bus_factory, clock)
        self.stats: Counter[str] = Counter()
        self.last_error: str | None = None
        self._queue: list[can.Message] = []
        self._lock = threading.Lock()
        self._wake = threading.Event()

    def open(self) -> "CanSender":
        """Open the bus before the thread starts: :class:`CanBusUnavailable` if it cannot be opened."""
        self.bus.open_or_raise()
        return self

    def submit(self, frames: Iterable[can.Message | None]) -> None:
        """Hand frames to the send thread (None entries are skipped); returns at once."""
        frames = [f for f in frames if f is not None]
        with self._lock:
            self._queue.extend(frames)
            self.stats["submitted"] += len(frames)
            over = len(self._queue) - self.max_queue
            if over > 0:
                del self._queue[:over]
                self.stats["dropped"] += over
        self._wake.set()

    def stop(self, timeout: float = 2.0) -> None:
        self._stop.set()
        self._wake.set()
        super().stop(timeout)

    def snapshot_stats(self) -> dict[str, int]:
        """A copy of ``stats`` with the bus's opens, reopens and errors."""
        with self._lock:
            out = dict(self.stats)
        b = self.bus
        out.update(
            tx_bus_opens=b.opens, tx_bus_reopens=b.reopens, tx_bus_errors=b.errors, tx_bus_open=int(b.bus is not None)
        )
        return out

    def _take(self) -> list[can.Message]:
        with self._lock:
            frames, self._queue = self._queue, []
            self._wake.clear()
        return frames

    def _send_all(self, bus: can.BusABC, frames: list[can.Message]) -> bool:
        """Send ``frames``; False (the rest dropped) when the bus failed."""
        for i, frame in enumerate(frames):
            try:
                bus.send(frame, timeout=self.bus.settings.send_timeout_s)
            except Exception as exc:  # noqa: BLE001 - CanError, OSError ...
                with self._lock:
                    self.stats["send_errors"] += 1
                    self.stats["dropped"] += len(frames) - i - 1
                self.last_error = f"send 0x{frame.arbitration_id:X}: {type(exc).__name__}: {exc}"
                self.bus.fail(exc, "send")
                return False
            with self._lock:
                self.stats["sent"] += 1
                self.stats[f"sent.0x{frame.arbitration_id:X}"] += 1
            self.bus.ok()
        return True

    def _run(self) -> None:
        due = {j.name: self.clock() for j in self.jobs}
        try:
            while not self._stop.is_set():
                bus = self.bus.get()
                if bus is None:
                    dropped = self._take()  # commands for a bus that is down would be stale when it is back
                    if dropped:
                        with self._lock:
                            self.stats["dropped"] += len(dropped)
                    continue
                if not self._send_all(bus, self._take()):
                    continue
                now = self.clock()
                wait = min(due.values()) - now if due else self.bus.settings.receive_timeout_s
                if wait > 0:
                    self._wake.wait(wait)
                    continue
                for job in self.jobs:
                    if due[job.name] > now:
                        continue
                    due[job.name] += job.period_s
                    if due[job.name] < now:  # fell behind: no burst of catch-up frames
                        due[job.name] = now + job.period_s
                    try:
                        frames = [f for f in job.make(now) if f is not None]
                    except Exception as exc:  # noqa: BLE001 - a failing producer skips its frames
                        with self._lock:
                            self.stats["producer_errors"] += 1
                        self.last_error = f"{job.name}: {exc!r}"
                        continue
                    if not self._send_all(bus, frames):
                        break
        finally:
            self.bus.close()
