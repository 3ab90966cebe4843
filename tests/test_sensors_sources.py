"""Sensor URLs, options, axes, the null source, and whole-take decoding with known answers."""

from __future__ import annotations

import queue

import numpy as np
import pytest

from appliance.errors import SensorError
from appliance.sensors import SensorReader, open_source, parse_axes, take_samples, write_take
from appliance.sensors.sources import HidSource, NullSource, SerialSource, map_axes
from appliance.sensors.samples import Sample
from offline_tools.sensor_take import make_take


def test_urls_make_the_right_sources():
    s = open_source("serial:///dev/ttyUSB0?baud=9600&protocol=line&units=ms2&axes=x-zy")
    assert isinstance(s, SerialSource)
    assert (s.port, s.baud, s.protocol, s.units) == ("/dev/ttyUSB0", 9600, "line", "ms2")
    assert isinstance(open_source("hid://057e:0306"), HidSource)
    assert isinstance(open_source("hidraw:///dev/hidraw3"), HidSource)
    assert isinstance(open_source("none"), NullSource)


@pytest.mark.parametrize("url,message", [
    ("serial:///dev/ttyUSB0?baud=9600&bud=1", "unknown option.*bud.*valid for serial"),
    ("serial:///dev/ttyUSB0?protocol=nmea", "protocol"),
    ("serial:///dev/ttyUSB0?units=furlongs", "units"),
    ("serial:///dev/ttyUSB0?baud=fast", "not a number"),
    ("serial:///dev/ttyUSB0?axes=xxz", "axes"),
    ("hid://nintendo", "VVVV:PPPP"),
    ("hid://057e:0306?leds=9", "out of range"),
    ("bluetooth://remote", "unknown kind"),
    ("replay://", "replay://path"),
    ("replay://missing.jsonl", "cannot read"),
])
def test_bad_urls_say_what_is_wrong(url, message):
    with pytest.raises(SensorError, match=message):
        open_source(url)


def test_axes_are_a_signed_permutation():
    axes = parse_axes("x-zy")
    (s,) = map_axes([Sample(0.0, 1.0, 2.0, 3.0)], axes)
    assert s == Sample(0.0, 1.0, -3.0, 2.0)
    assert parse_axes("-y,x,z") == ((1, -1.0), (0, 1.0), (2, 1.0))


def test_hid_without_a_remote_explains_pairing():
    source = open_source("hid://057e:0306")
    with pytest.raises(SensorError, match="bluetoothctl"):
        source.open()
    with pytest.raises(SensorError, match="does not exist"):
        open_source("hidraw:///dev/hidraw-none").open()


def test_serial_without_an_adapter_says_so():
    with pytest.raises(SensorError, match="plugged in"):
        open_source("serial:///dev/ttyUSB-none").open()


def test_null_source_reads_nothing_and_reader_stops_promptly():
    q = queue.Queue()
    reader = SensorReader("none", q, read_timeout=0.05)
    reader.start()
    assert q.get(timeout=2).state == "connecting"
    assert q.get(timeout=2).state == "connected"
    reader.stop()
    assert not reader.is_alive()
    assert reader.state == "stopped"


def test_retries_for_a_missing_device_are_logged_once_not_every_backoff(caplog):
    """No remote for a night: the reader retries every 1.5 s; the journal gets one line, and the
    main loop still sees every state change."""
    q = queue.Queue()
    reader = SensorReader("serial:///dev/ttyUSB-none", q, backoff=(0.01, 0.02), read_timeout=0.05)
    with caplog.at_level("INFO", logger="appliance.sensors.reader"):
        reader.start()
        states = [q.get(timeout=2).state for _ in range(8)]
        reader.stop()
    assert states[:2] == ["connecting", "waiting"] and states.count("waiting") >= 3
    lines = [r.getMessage() for r in caplog.records]
    assert sum(": waiting (" in line for line in lines) == 1, lines
    assert sum(": connecting" in line for line in lines) == 1, lines


@pytest.mark.parametrize("device,tolerance", [("wiimote", 0.012), ("witmotion", 0.0005),
                                              ("csv", 0.0001)])
def test_whole_take_decodes_to_what_was_simulated(tmp_path, device, tolerance):
    t = np.arange(300) / 100.0
    g = np.stack([0.5 * np.sin(2 * np.pi * t), np.cos(2 * np.pi * 0.5 * t), 1 - t / 3], axis=1)
    header, records = make_take(g, device, 100.0)
    path = tmp_path / f"{device}.jsonl"
    write_take(path, header, records)
    got = take_samples(f"replay://{path}")
    assert got.shape == (300, 4)
    assert np.all(np.diff(got[:, 0]) > 0)
    assert np.abs(got[:, 1:] - g).max() < tolerance


def test_take_samples_with_axes_and_bad_calibration(shared_data):
    from pathlib import Path

    data = Path(__file__).parent / "data"
    plain = take_samples(data / "wiimote_bad_calibration.jsonl")
    swapped = take_samples(f"replay://{data / 'wiimote_bad_calibration.jsonl'}?axes=zy-x")
    assert np.allclose(swapped[:, 1], plain[:, 3]) and np.allclose(swapped[:, 3], -plain[:, 1])
    # decoded with the backup block, the simulated remote's calibration: a sane g range
    norm = np.linalg.norm(plain[:, 1:], axis=1)
    assert 0.8 < np.median(norm) < 2.5
