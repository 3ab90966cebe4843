"""WitMotion binary packets and the text line protocol, on byte-exact input."""

from __future__ import annotations

import pytest

from appliance.errors import SensorError
from appliance.sensors import Sample
from appliance.sensors import witmotion as wit
from appliance.sensors.line_protocol import LineParser

# 0x55 0x51, az = 0x0800 = 2048 counts = 1 g, temperature 0x09c4 = 25.00 C, checksum 0x7b
ONE_G_Z = bytes.fromhex("5551000000000008c4097b")


def test_accel_packet_is_byte_exact():
    assert wit.accel_packet(0.0, 0.0, 1.0) == ONE_G_Z
    assert wit.accel_packet(-1.0, 0.0, 0.0)[2:4] == bytes.fromhex("00f8")  # -2048 LE
    assert wit.accel_packet(99.0, -99.0, 0.0)[2:6] == bytes.fromhex("ff7f0080")  # clipped


def test_parser_decodes_g_and_skips_other_packet_types():
    gyro = bytes([0x55, 0x52]) + bytes(8)
    gyro += bytes([sum(gyro) & 0xFF])
    parser = wit.WitMotionParser()
    assert parser.feed(gyro + ONE_G_Z + gyro, t=2.0) == [Sample(2.0, 0.0, 0.0, 1.0)]
    (s,) = parser.feed(wit.accel_packet(0.5, -2.25, 15.9))
    assert (s.ax, s.ay, s.az) == pytest.approx((0.5, -2.25, 15.9), abs=16 / 32768)


def test_bad_checksum_gives_nothing_and_resync_after_noise():
    parser = wit.WitMotionParser()
    bad = ONE_G_Z[:10] + bytes([ONE_G_Z[10] ^ 1])
    assert parser.feed(bad) == []
    assert parser.bad_packets == 1
    noise = bytes.fromhex("0155aa55ff00")
    assert parser.feed(noise + ONE_G_Z + ONE_G_Z) == [Sample(0.0, 0.0, 0.0, 1.0)] * 2


def test_packets_split_across_reads():
    parser = wit.WitMotionParser()
    stream = ONE_G_Z * 3
    out = []
    for i in range(0, len(stream), 4):
        out += parser.feed(stream[i:i + 4])
    assert len(out) == 3


def test_commands_are_byte_exact():
    assert wit.UNLOCK == bytes.fromhex("ffaa6988b5")
    assert wit.SAVE == bytes.fromhex("ffaa000000")
    assert wit.rate_command(100) == bytes.fromhex("ffaa030900")
    assert wit.rate_command(10) == bytes.fromhex("ffaa030600")
    assert wit.baud_command(115200) == bytes.fromhex("ffaa040600")
    with pytest.raises(SensorError, match="rate 33"):
        wit.rate_command(33)
    with pytest.raises(SensorError, match="baud 1234"):
        wit.baud_command(1234)


def test_lines_with_any_separator():
    parser = LineParser()
    out = parser.feed(b"0.1,0.2,0.98\n1 2 3\r\n-1;0;0\n\t4,\t5 ;6\n", t=1.0)
    assert out == [Sample(1.0, 0.1, 0.2, 0.98), Sample(1.0, 1, 2, 3), Sample(1.0, -1, 0, 0),
                   Sample(1.0, 4, 5, 6)]


def test_units_ms2_and_raw():
    assert LineParser("ms2").feed(b"0,0,9.80665\n") == [Sample(0.0, 0.0, 0.0, 1.0)]
    (s,) = LineParser("raw", counts_per_g=16384).feed(b"16384 -8192 0\n")
    assert (s.ax, s.ay, s.az) == (1.0, -0.5, 0.0)
    with pytest.raises(SensorError, match="units"):
        LineParser("furlongs")


def test_banners_partial_lines_and_non_finite_values_are_skipped():
    parser = LineParser()
    assert parser.feed(b"MPU6050 ready\nax,ay,az\n0.1,0.2") == []
    assert parser.feed(b",0.3\nnan,0,0\n1,2\n1,2,3,4\ninf,1,1\n") == [Sample(0.0, 0.1, 0.2, 0.3)]
    assert parser.bad_lines == 6


def test_endless_garbage_without_newline_does_not_grow_the_buffer():
    parser = LineParser()
    for _ in range(100):
        parser.feed(b"x" * 100)
    assert len(parser._buffer) <= 256 + 100
    assert parser.feed(b"\n1,1,1\n") == [Sample(0.0, 1, 1, 1)]
