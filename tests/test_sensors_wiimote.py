"""Wii Remote report parsing and driver start-up on byte-exact reports."""

from __future__ import annotations

import pytest

from appliance.sensors import ButtonEvent, Sample
from appliance.sensors import wiimote as wm
from appliance.sensors.recording import Record, Take, make_header
from appliance.sensors.replay import ReplayRemote

# The calibration block printed on wiibrew for a real remote (EEPROM 0x0020).
WIIBREW_BLOCK = bytes.fromhex("828282159c9c9e38403e")


def test_calibration_block_from_a_real_remote():
    assert wm.calibration_checksum(WIIBREW_BLOCK) == 0x3E
    cal = wm.parse_calibration(WIIBREW_BLOCK)
    # zero: 0x82 << 2 | low bits --XXYYZZ of 0x15 = 01 01 01; 1 g: 0x9c/0x9c/0x9e with 0x38 = 11 10 00
    assert cal == wm.Calibration(zero=(521, 521, 521), one_g=(627, 626, 632))


def test_calibration_checksum_failure_and_bad_spans_are_rejected():
    broken = WIIBREW_BLOCK[:9] + bytes([0x3F])
    assert wm.parse_calibration(broken) is None
    assert wm.parse_calibration(WIIBREW_BLOCK[:9]) is None  # short
    flat = bytes([0x80, 0x80, 0x80, 0, 0x80, 0x80, 0x80, 0, 0x40])  # 1 g point == zero point
    assert wm.parse_calibration(flat + bytes([wm.calibration_checksum(flat)])) is None


def test_calibration_encode_round_trip():
    cal = wm.Calibration(zero=(517, 510, 522), one_g=(621, 614, 627))
    assert wm.parse_calibration(wm.encode_calibration(cal)) == cal
    assert wm.encode_calibration(wm.parse_calibration(WIIBREW_BLOCK)) == WIIBREW_BLOCK


def test_output_reports_are_byte_exact():
    assert wm.leds_report(0b0001) == bytes.fromhex("1110")
    assert wm.leds_report(0b1001) == bytes.fromhex("1190")
    assert wm.mode_report() == bytes.fromhex("120431")
    assert wm.mode_report(0x30, continuous=False) == bytes.fromhex("120030")
    assert wm.status_request() == bytes.fromhex("1500")
    assert wm.read_memory_request(0x0016, 10) == bytes.fromhex("1700000016000a")


def test_accelerometer_report_with_low_bits_in_the_button_bytes():
    # b0 = 0x60: X low bits 11; b1 = 0x20: Y bit 1 set, Z bit 1 clear; no buttons
    report = wm.decode_report(bytes.fromhex("316020828" "29e"))
    assert report.accel == (0x82 << 2 | 3, 0x82 << 2 | 2, 0x9E << 2)
    assert report.buttons == 0
    parser = wm.WiimoteParser(wm.parse_calibration(WIIBREW_BLOCK))
    (sample,) = parser.feed(bytes.fromhex("31602082829e"), t=1.5)
    assert sample.t == 1.5
    assert sample.ax == pytest.approx(2 / 106)
    assert sample.ay == pytest.approx(1 / 105)
    assert sample.az == pytest.approx(1.0)


def test_buttons_are_events_on_change_only():
    parser = wm.WiimoteParser()
    assert parser.feed(bytes.fromhex("3000"), 0.0) == []  # 3 bytes needed: short, dropped
    assert parser.feed(bytes.fromhex("300008"), 0.1) == [ButtonEvent(0.1, "A", True)]
    assert parser.feed(bytes.fromhex("300008"), 0.2) == []
    events = parser.feed(bytes.fromhex("301080"), 0.3)  # + and home pressed, A released
    assert set(events) == {ButtonEvent(0.3, "+", True), ButtonEvent(0.3, "home", True),
                           ButtonEvent(0.3, "A", False)}
    # accelerometer low bits (0x60 / 0x60) are not buttons
    out = parser.feed(bytes.fromhex("317060808080"), 0.4)
    assert [e for e in out if isinstance(e, ButtonEvent)] == [ButtonEvent(0.4, "home", False)]
    assert isinstance(out[-1], Sample)


def test_every_button_has_a_name():
    parser = wm.WiimoteParser()
    events = parser.feed(bytes([0x30, 0x1F, 0x9F]))
    assert sorted(e.button for e in events) == sorted(wm.BUTTON_NAMES)


def test_status_read_reply_and_ack_reports():
    status = wm.decode_report(bytes.fromhex("20000012" "0000c8")).status
    assert status == wm.Status(battery_low=False, extension=True, speaker=False, ir=False,
                               leds=1, battery=200)
    reply = wm.decode_report(bytes.fromhex("21000090" "0016") + WIIBREW_BLOCK + bytes(6)).read
    assert reply == wm.ReadReply(address=0x0016, error=0, data=WIIBREW_BLOCK)
    error = wm.decode_report(bytes.fromhex("21000008" "fffe") + bytes(16)).read
    assert error.error == 8 and error.data == b"\0"
    assert wm.decode_report(bytes.fromhex("2200001203")).ack == wm.Ack(report=0x12, error=3)


@pytest.mark.parametrize("rid,has_accel", [(0x30, False), (0x31, True), (0x32, False),
                                           (0x33, True), (0x34, False), (0x35, True),
                                           (0x36, False), (0x37, True), (0x3E, False)])
def test_which_data_reports_carry_the_accelerometer(rid, has_accel):
    length = wm.REPORT_LENGTHS[rid]
    raw = bytes([rid, 0, 0x08]) + bytes([0x80] * (length - 3))
    report = wm.decode_report(raw)
    assert (report.accel is not None) == has_accel
    assert report.buttons == 0x0008
    assert wm.decode_report(raw[:-1]) is None


def test_extension_only_and_unknown_reports():
    report = wm.decode_report(bytes([0x3D]) + bytes(21))
    assert report.buttons is None and report.accel is None
    assert wm.decode_report(bytes([0x3D]) + bytes(5)) is None
    assert wm.decode_report(bytes([0x42, 0, 0, 0, 0, 0])) is None
    assert wm.decode_report(b"") is None


def _session_take(primary: bytes, backup: bytes, reports: int = 5) -> Take:
    """What a remote answers to WiimoteDriver.start, then a few 0x31 reports at 1 g on Z."""
    from offline_tools.sensor_take import _read_reply, _status_report

    records = [Record(0.0, "out", wm.leds_report(1)), Record(0.001, "out", wm.status_request()),
               Record(0.002, "out", wm.read_memory_request(0x16, 10)),
               Record(0.010, "in", _status_report(0)), Record(0.011, "out", wm.mode_report()),
               Record(0.020, "in", _read_reply(0x16, primary)),
               Record(0.021, "out", wm.read_memory_request(0x20, 10)),
               Record(0.030, "in", _read_reply(0x20, backup)),
               Record(0.031, "out", wm.mode_report())]
    for i in range(reports):
        records.append(Record(0.04 + i / 100, "in", bytes.fromhex("3100008282" "9e")))
    return Take(make_header("hid", vendor_id="057e", product_id="0306"), records)


def _start(take: Take) -> tuple[wm.WiimoteDriver, ReplayRemote, list]:
    remote = ReplayRemote(take, speed=0)
    device = remote.device()
    device.open(0x057E, 0x0306)
    driver = wm.WiimoteDriver(device, lambda: remote.last_time, reply_timeout=0.5)
    driver.start()
    samples = []
    while not remote.finished:
        samples += driver.read(0.05)
    return driver, remote, samples


def test_driver_falls_back_to_the_backup_block_when_the_checksum_fails():
    broken = WIIBREW_BLOCK[:9] + bytes([0x00])
    driver, remote, samples = _start(_session_take(broken, WIIBREW_BLOCK))
    assert driver.calibration_source == "eeprom 0x0020 (backup)"
    assert driver.parser.calibration.zero == (521, 521, 521)
    assert remote.unmatched_writes == 0 and remote.skipped_writes == 0
    assert len(samples) == 5 and all(s.az == pytest.approx(1.0) for s in samples)
    assert samples[0].t == pytest.approx(0.04)


def test_driver_uses_typical_values_when_both_blocks_are_bad():
    broken = WIIBREW_BLOCK[:9] + bytes([0x00])
    driver, remote, samples = _start(_session_take(broken, broken))
    assert driver.calibration_source == "default"
    assert driver.parser.calibration == wm.DEFAULT_CALIBRATION
    assert samples[0].az == pytest.approx((632 - 512) / 104)
