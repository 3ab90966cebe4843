"""Nintendo Wii Remote (RVL-CNT-01, -TR) over HID: report parsing and the driver.

The parsing half (`decode_report`, `parse_calibration`, `WiimoteParser`) is pure and works on
report bytes as hidapi returns them (report id first). The driver (`WiimoteDriver`) talks to any
object with hidapi's device interface (`write`, `read(n, timeout_ms)`, `close`): a real hidraw
device, or a replayed remote from `appliance.sensors.replay`.

Protocol facts used (wiibrew "Wiimote"):
- output 0x11 LEDs (high nibble), 0x12 reporting mode (flag 0x04 = continuous, then the mode),
  0x15 status request, 0x17 read memory (space, 24-bit address, 16-bit size; big endian);
  bit 0 of every output report's first byte is the rumble motor, kept off here;
- input 0x20 status (buttons, flags, battery): after it the remote stops the data stream until
  the mode is set again; 0x21 read reply (size-1 and error in one byte, low 16 bits of the
  address, 16 data bytes); 0x22 acknowledge; 0x30-0x37 and 0x3e/0x3f data reports, 0x3d
  extension bytes only;
- accelerometer in 0x31/0x33/0x35/0x37 at bytes 3-5: 8 high bits per axis, the low bits ride in
  the button bytes (X bits 1-0 in bits 6-5 of the first, Y bit 1 in bit 5 and Z bit 1 in bit 6
  of the second);
- calibration at EEPROM 0x0016 (backup copy at 0x0020): zero point and 1 g point, each 3 high
  bytes + one byte of low bits packed as --XXYYZZ, one unknown byte, then a checksum equal to
  the low byte of (sum of the 9 bytes before it + 0x55).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from typing import Callable, NamedTuple, Protocol

from appliance.errors import SensorError
from appliance.sensors.samples import ButtonEvent, Sample

log = logging.getLogger(__name__)

NINTENDO_VENDOR_ID = 0x057E
WIIMOTE_PRODUCT_IDS = (0x0306, 0x0330)  # RVL-CNT-01, RVL-CNT-01-TR (Motion Plus inside)

# Output reports
OUT_LEDS = 0x11
OUT_MODE = 0x12
OUT_STATUS_REQUEST = 0x15
OUT_READ_MEMORY = 0x17
CONTINUOUS = 0x04
MODE_BUTTONS_ACCEL = 0x31

# Input reports
IN_STATUS = 0x20
IN_READ_REPLY = 0x21
IN_ACK = 0x22

# Length of each input report, report id included; shorter reads are dropped as damaged.
REPORT_LENGTHS = {
    0x20: 7, 0x21: 22, 0x22: 5, 0x30: 3, 0x31: 6, 0x32: 11, 0x33: 18, 0x34: 22,
    0x35: 22, 0x36: 22, 0x37: 22, 0x3D: 22, 0x3E: 22, 0x3F: 22,
}
ACCEL_REPORTS = frozenset({0x31, 0x33, 0x35, 0x37})

CALIBRATION_ADDRESS = 0x0016
CALIBRATION_BACKUP_ADDRESS = 0x0020
CALIBRATION_SIZE = 10

# (byte of the two button bytes, bit mask) -> button name used in ButtonEvent
BUTTON_BITS = (
    (0, 0x01, "left"), (0, 0x02, "right"), (0, 0x04, "down"), (0, 0x08, "up"), (0, 0x10, "+"),
    (1, 0x01, "2"), (1, 0x02, "1"), (1, 0x04, "B"), (1, 0x08, "A"), (1, 0x10, "-"),
    (1, 0x80, "home"),
)
BUTTON_NAMES = tuple(name for _, _, name in BUTTON_BITS)
BUTTON_MASK = 0x1F9F  # the button bits of (first << 8 | second); the rest carry accel bits


class Calibration(NamedTuple):
    """Accelerometer zero and 1 g points per axis, in 10-bit counts."""

    zero: tuple[int, int, int]
    one_g: tuple[int, int, int]

    def to_g(self, raw: tuple[int, int, int]) -> tuple[float, float, float]:
        return tuple((r - z) / (o - z) for r, z, o in zip(raw, self.zero, self.one_g))


# A typical remote's figures (about 104 counts per g); used when both EEPROM blocks are bad.
DEFAULT_CALIBRATION = Calibration(zero=(512, 512, 512), one_g=(616, 616, 616))


class Status(NamedTuple):
    battery_low: bool
    extension: bool
    speaker: bool
    ir: bool
    leds: int
    battery: int  # 0-255; about 0xC8 when fresh


class ReadReply(NamedTuple):
    address: int  # low 16 bits of the address read
    error: int  # 0 ok, 7 write-only register, 8 no such address
    data: bytes


class Ack(NamedTuple):
    report: int
    error: int


@dataclass(frozen=True)
class Report:
    """One decoded input report. Fields a report does not carry are None."""

    report_id: int
    buttons: int | None = None
    accel: tuple[int, int, int] | None = None
    status: Status | None = None
    read: ReadReply | None = None
    ack: Ack | None = None


def calibration_checksum(block: bytes) -> int:
    """Checksum of a 10-byte calibration block: low byte of (sum of its first 9 bytes + 0x55)."""
    return (sum(block[:9]) + 0x55) & 0xFF


def parse_calibration(block: bytes) -> Calibration | None:
    """Decode a 10-byte EEPROM calibration block; None when it is short, fails its checksum,
    or gives a 1 g point that is not above the zero point (which would divide by zero or flip
    an axis)."""
    if len(block) < CALIBRATION_SIZE or calibration_checksum(block) != block[9]:
        return None
    low_zero, low_one = block[3], block[7]
    zero = tuple((block[i] << 2) | ((low_zero >> (4 - 2 * i)) & 3) for i in range(3))
    one = tuple((block[4 + i] << 2) | ((low_one >> (4 - 2 * i)) & 3) for i in range(3))
    if any(o <= z for z, o in zip(zero, one)):
        return None
    return Calibration(zero=zero, one_g=one)


def encode_calibration(cal: Calibration, extra: int = 0x40) -> bytes:
    """The 10-byte EEPROM block for `cal` (inverse of `parse_calibration`), checksum included."""
    def pack(values):
        low = 0
        for i, v in enumerate(values):
            low |= (v & 3) << (4 - 2 * i)
        return bytes(v >> 2 for v in values) + bytes([low])

    body = pack(cal.zero) + pack(cal.one_g) + bytes([extra])
    return body + bytes([(sum(body) + 0x55) & 0xFF])


def _accel_from(report: bytes) -> tuple[int, int, int]:
    b0, b1 = report[1], report[2]
    x = (report[3] << 2) | ((b0 >> 5) & 0x03)
    y = (report[4] << 2) | ((b1 >> 4) & 0x02)
    z = (report[5] << 2) | ((b1 >> 5) & 0x02)
    return x, y, z


def decode_report(report: bytes) -> Report | None:
    """Decode one input report (report id first). None for unknown ids or short reports."""
    if not report:
        return None
    rid = report[0]
    need = REPORT_LENGTHS.get(rid)
    if need is None or len(report) < need:
        return None
    if rid == 0x3D:
        return Report(rid)
    buttons = ((report[1] << 8) | report[2]) & BUTTON_MASK
    if rid == IN_STATUS:
        flags = report[3]
        status = Status(bool(flags & 1), bool(flags & 2), bool(flags & 4), bool(flags & 8),
                        flags >> 4, report[6])
        return Report(rid, buttons=buttons, status=status)
    if rid == IN_READ_REPLY:
        size = (report[3] >> 4) + 1
        reply = ReadReply((report[4] << 8) | report[5], report[3] & 0x0F, bytes(report[6:6 + size]))
        return Report(rid, buttons=buttons, read=reply)
    if rid == IN_ACK:
        return Report(rid, buttons=buttons, ack=Ack(report[3], report[4]))
    accel = _accel_from(report) if rid in ACCEL_REPORTS else None
    return Report(rid, buttons=buttons, accel=accel)


class WiimoteParser:
    """Turns decoded reports into samples (g, with the current calibration) and button events.

    Stateful only in the last button state (so events fire on change) and the calibration.
    """

    def __init__(self, calibration: Calibration = DEFAULT_CALIBRATION):
        self.calibration = calibration
        self.buttons = 0

    def handle(self, report: Report | None, t: float) -> list[Sample | ButtonEvent]:
        if report is None:
            return []
        out: list[Sample | ButtonEvent] = []
        if report.buttons is not None and report.buttons != self.buttons:
            changed = report.buttons ^ self.buttons
            for byte, mask, name in BUTTON_BITS:
                bit = mask << (8 if byte == 0 else 0)
                if changed & bit:
                    out.append(ButtonEvent(t, name, bool(report.buttons & bit)))
            self.buttons = report.buttons
        if report.accel is not None:
            out.append(Sample(t, *self.calibration.to_g(report.accel)))
        return out

    def feed(self, report: bytes, t: float = 0.0) -> list[Sample | ButtonEvent]:
        """Parse one raw input report; never raises on damaged bytes."""
        return self.handle(decode_report(bytes(report)), t)


# Output report builders (rumble bit kept off)
def leds_report(leds: int) -> bytes:
    """LEDs 1-4 as bits 0-3 of `leds`."""
    return bytes([OUT_LEDS, (leds & 0x0F) << 4])


def mode_report(mode: int = MODE_BUTTONS_ACCEL, continuous: bool = True) -> bytes:
    return bytes([OUT_MODE, CONTINUOUS if continuous else 0x00, mode])


def status_request() -> bytes:
    return bytes([OUT_STATUS_REQUEST, 0x00])


def read_memory_request(address: int, size: int) -> bytes:
    """Read `size` bytes of EEPROM at `address` (the remote answers in 16-byte 0x21 replies)."""
    return bytes([OUT_READ_MEMORY, 0x00]) + address.to_bytes(3, "big") + size.to_bytes(2, "big")


class HidDevice(Protocol):
    """What the driver needs of a device: hidapi's `device` after `open`/`open_path`."""

    def write(self, data: bytes) -> int: ...
    def read(self, max_length: int, timeout_ms: int = 0) -> list[int]: ...
    def close(self) -> None: ...


GONE_HINT = ("the remote went out of range, its batteries ran flat, or it was switched off; "
             "it will be waited for")


class WiimoteDriver:
    """Brings a Wii Remote from open to a stream of samples, and keeps it streaming.

    Parameters
    ----------
    device : HidDevice
        An opened hidapi-like device.
    clock : callable () -> float
        Time stamp for reports read now, in seconds. For a live remote the source's monotonic
        clock; for a replay, the recorded time of the report just read.
    leds : int
        LED pattern to show (bits 0-3 = LEDs 1-4), so the dancer sees the box has the remote.
    """

    READ_SIZE = 32

    def __init__(self, device: HidDevice, clock: Callable[[], float], *, leds: int = 0x01,
                 reply_timeout: float = 1.0, name: str = "Wii Remote"):
        self.device = device
        self.clock = clock
        self.leds = leds
        self.reply_timeout = reply_timeout
        self.name = name
        self.parser = WiimoteParser()
        self.calibration_source = "default"
        self.status: Status | None = None
        self._pending: list[Sample | ButtonEvent] = []
        self._deferred_error: SensorError | None = None

    # I/O with the device, hidapi's OSError turned into our SensorError
    def _write(self, report: bytes) -> None:
        try:
            self.device.write(report)
        except (OSError, ValueError) as exc:
            raise SensorError(f"{self.name}: writing report 0x{report[0]:02x} failed ({exc}): "
                              f"{GONE_HINT}") from exc

    def _read_one(self, timeout: float) -> bytes:
        try:
            data = self.device.read(self.READ_SIZE, max(0, int(timeout * 1000)))
        except (OSError, ValueError) as exc:
            raise SensorError(f"{self.name}: read failed ({exc}): {GONE_HINT}") from exc
        return bytes(data)

    def start(self) -> None:
        """LEDs, a status request, the calibration (backup block if the first fails its
        checksum, defaults if both do), then continuous buttons + accelerometer reports."""
        self._write(leds_report(self.leds))
        self._write(status_request())
        cal = self._read_calibration(CALIBRATION_ADDRESS)
        if cal is not None:
            self.calibration_source = "eeprom 0x0016"
        else:
            log.warning("%s: calibration block at 0x0016 is bad; trying the backup at 0x0020",
                        self.name)
            cal = self._read_calibration(CALIBRATION_BACKUP_ADDRESS)
            self.calibration_source = "eeprom 0x0020 (backup)"
        if cal is None:
            log.warning("%s: both calibration blocks are bad; using typical values", self.name)
            cal, self.calibration_source = DEFAULT_CALIBRATION, "default"
        self.parser.calibration = cal
        self._write(mode_report())

    def _read_calibration(self, address: int) -> Calibration | None:
        self._write(read_memory_request(address, CALIBRATION_SIZE))
        deadline = time.monotonic() + self.reply_timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                log.warning("%s: no answer to reading 0x%04x", self.name, address)
                return None
            raw = self._read_one(min(left, 0.1))
            if not raw:
                continue
            report = decode_report(raw)
            if report is not None and report.read is not None and report.read.address == address:
                if report.read.error:
                    log.warning("%s: reading 0x%04x failed with error %d", self.name, address,
                                report.read.error)
                    return None
                return parse_calibration(report.read.data)
            self._pending.extend(self._handle(report))

    def _handle(self, report: Report | None) -> list[Sample | ButtonEvent]:
        if report is not None and report.status is not None:
            self.status = report.status
            if report.status.battery_low:
                log.warning("%s: battery low (%d/255)", self.name, report.status.battery)
            # After a status report the remote stops streaming until the mode is set again.
            self._write(mode_report())
        return self.parser.handle(report, self.clock())

    def read(self, timeout: float) -> list[Sample | ButtonEvent]:
        """Samples and button events that arrive within `timeout` seconds (at least one report
        is waited for; then whatever is already queued is drained without waiting)."""
        if self._deferred_error is not None:
            error, self._deferred_error = self._deferred_error, None
            raise error
        out, self._pending = self._pending, []
        try:
            raw = self._read_one(timeout)
            while raw:
                out.extend(self._handle(decode_report(raw)))
                if len(out) >= 64:
                    break
                raw = self._read_one(0)
        except SensorError as exc:
            if not out:
                raise
            # Hand over what arrived before the remote went away; report the loss next time.
            self._deferred_error = exc
        return out

    def close(self) -> None:
        try:
            self.device.close()
        except OSError:
            pass
