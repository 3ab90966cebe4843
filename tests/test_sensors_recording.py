"""The take format: round trip, and damaged files named by file:line."""

from __future__ import annotations

import json

import pytest

from appliance.errors import SensorError
from appliance.sensors import TakeWriter, make_header, read_take


def test_round_trip(tmp_path):
    path = tmp_path / "take.jsonl"
    with TakeWriter(path, make_header("hid", vendor_id="057e", product_id="0306")) as w:
        w.write(0.0, "out", b"\x12\x04\x31")
        w.write(0.01, "in", bytes.fromhex("31602082829e"))
        w.event(0.5, "gone")
        w.event(1.5, "back")
    take = read_take(path)
    assert take.header["transport"] == "hid" and take.header["product_id"] == "0306"
    assert [(r.t, r.dir, r.data, r.event) for r in take.records] == [
        (0.0, "out", b"\x12\x04\x31", None), (0.01, "in", bytes.fromhex("31602082829e"), None),
        (0.5, None, b"", "gone"), (1.5, None, b"", "back")]
    assert take.duration == 1.5
    first = json.loads(path.read_text().splitlines()[1])
    assert first == {"t": 0.0, "dir": "out", "hex": "120431"}


def _write(tmp_path, *lines):
    path = tmp_path / "bad.jsonl"
    header = json.dumps(make_header("serial", baud=9600, protocol="line"))
    path.write_text("\n".join((header,) + lines) + "\n")
    return path


@pytest.mark.parametrize("line,message", [
    ('{"t": 0.1, "hex": "zz"}', "hex"),
    ('{"hex": "00"}', 't"'),
    ('{"t": 0.1, "dir": "sideways", "hex": "00"}', "dir"),
    ('{"t": 0.1, "event": "exploded"}', "event"),
    ('{"t": 0.05, "hex": "00"}', "backwards"),
    ('not json', "not JSON"),
])
def test_damaged_lines_are_named(tmp_path, line, message):
    path = _write(tmp_path, '{"t": 0.08, "hex": "00"}', line, '{"t": 0.2, "hex": "00"}')
    with pytest.raises(SensorError, match=message) as info:
        read_take(path)
    assert f"{path}:3" in str(info.value)


def test_header_is_checked(tmp_path):
    path = tmp_path / "x.jsonl"
    path.write_text('{"t": 0, "hex": "00"}\n')
    with pytest.raises(SensorError, match="header"):
        read_take(path)
    path.write_text("")
    with pytest.raises(SensorError, match="empty"):
        read_take(path)
    with pytest.raises(SensorError, match="cannot read"):
        read_take(tmp_path / "missing.jsonl")


def test_a_recorder_killed_mid_line_loses_only_that_line(tmp_path):
    path = _write(tmp_path, '{"t": 0.1, "hex": "0a"}', '{"t": 0.2, "he')
    assert len(read_take(path).records) == 1
