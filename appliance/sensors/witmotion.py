"""WitMotion WT901 / JY901 (and kin) binary serial protocol: parser and configuration commands.

Every packet is 11 bytes: 0x55, a type, 8 data bytes, and the low byte of the sum of the first
10 bytes. Type 0x51 carries acceleration: three int16 little endian, full scale +-16 g, then the
temperature. Other types (0x50 time, 0x52 gyro, 0x53 angles, 0x54 magnetometer, 0x59
quaternion, ...) are checked and skipped. A byte stream that starts mid-packet, or has noise in
it, is resynchronised by sliding to the next 0x55 whose packet checksum holds.

Commands are 5 bytes: FF AA register dataL dataH; settings are lost at power-off unless `SAVE`
follows them, and newer firmware wants `UNLOCK` first.
"""

from __future__ import annotations

from appliance.errors import SensorError
from appliance.sensors.samples import Sample

HEADER = 0x55
PACKET_SIZE = 11
TYPE_ACCEL = 0x51
FULL_SCALE_G = 16.0

UNLOCK = bytes([0xFF, 0xAA, 0x69, 0x88, 0xB5])
SAVE = bytes([0xFF, 0xAA, 0x00, 0x00, 0x00])

# Output rate register 0x03 codes (Hz -> code), from WitMotion's SDK (RRATE_*).
RATE_CODES = {0.2: 0x01, 0.5: 0x02, 1: 0x03, 2: 0x04, 5: 0x05, 10: 0x06, 20: 0x07, 50: 0x08,
              100: 0x09, 200: 0x0B}
# Baud register 0x04 codes (WIT_BAUD_*); some older models number them differently: check the
# model's manual before saving a baud change, or the sensor is lost until you find its new baud.
BAUD_CODES = {4800: 0x01, 9600: 0x02, 19200: 0x03, 38400: 0x04, 57600: 0x05, 115200: 0x06,
              230400: 0x07, 460800: 0x08, 921600: 0x09}


def checksum(packet: bytes) -> int:
    return sum(packet[:10]) & 0xFF


def rate_command(hz: float) -> bytes:
    """Command setting the output rate to `hz` (one of RATE_CODES)."""
    if hz not in RATE_CODES:
        raise SensorError(f"WitMotion output rate {hz} Hz is not one of "
                          f"{sorted(RATE_CODES)} Hz")
    return bytes([0xFF, 0xAA, 0x03, RATE_CODES[hz], 0x00])


def baud_command(baud: int) -> bytes:
    if baud not in BAUD_CODES:
        raise SensorError(f"WitMotion baud {baud} is not one of {sorted(BAUD_CODES)}")
    return bytes([0xFF, 0xAA, 0x04, BAUD_CODES[baud], 0x00])


def accel_packet(ax: float, ay: float, az: float, temperature_c: float = 25.0) -> bytes:
    """The 0x51 packet a sensor reading (ax, ay, az) g would send (clipped to full scale)."""
    def int16(g):
        return max(-32768, min(32767, round(g / FULL_SCALE_G * 32768)))

    body = bytes([HEADER, TYPE_ACCEL])
    for value in (int16(ax), int16(ay), int16(az), round(temperature_c * 100)):
        body += int(value).to_bytes(2, "little", signed=True)
    return body + bytes([sum(body) & 0xFF])


class WitMotionParser:
    """Byte stream -> `Sample`s in g. Pure: `feed(data, t)` stamps samples with `t`."""

    def __init__(self):
        self._buffer = bytearray()
        self.bad_packets = 0

    def feed(self, data: bytes, t: float = 0.0) -> list[Sample]:
        buf = self._buffer
        buf.extend(data)
        out: list[Sample] = []
        start = 0
        while True:
            start = buf.find(HEADER, start)
            if start < 0:
                start = len(buf)
                break
            if len(buf) - start < PACKET_SIZE:
                break
            packet = buf[start:start + PACKET_SIZE]
            if checksum(packet) != packet[10]:
                self.bad_packets += 1
                start += 1  # a 0x55 inside noise or data: slide on to the next one
                continue
            if packet[1] == TYPE_ACCEL:
                ax, ay, az = (int.from_bytes(packet[2 + 2 * i:4 + 2 * i], "little", signed=True)
                              * (FULL_SCALE_G / 32768.0) for i in range(3))
                out.append(Sample(t, ax, ay, az))
            start += PACKET_SIZE
        del buf[:start]
        return out
