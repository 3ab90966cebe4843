"""Untrusted bytes at the box's doors (take files, config values, the control socket, the command
line) give clear errors of the product's own type, never an escaping exception."""

from __future__ import annotations

import json
import os
import queue
import socket
import threading
import time

import pytest

from appliance import cli
from appliance.config import ConfigError, defaults, parse_config, parse_setting
from appliance.control import MAX_LINE, ControlServer, send_command
from appliance.errors import SensorError
from appliance.sensors import SensorReader
from appliance.sensors.recording import read_take
from appliance.sensors.sources import open_source

HEADER = '{"format": "dancebox-sensor-take", "version": 1, "transport": "hid"}'
SERIAL = '{"format": "dancebox-sensor-take", "version": 1, "transport": "serial", "protocol": "line"}'


@pytest.mark.parametrize("line, why", [
    ("[" * 100000 + "]" * 100000, "nested more than 64"),
    ('{"t": ' + "9" * 5000 + ', "hex": "00"}', "not a take line"),
    ('{"t": NaN, "hex": "00"}', "NaN is not a number"),
    ('{"t": Infinity, "hex": "00"}', "Infinity is not a number"),
    ('{"t": 1e308, "hex": "00"}', '"t" must be seconds'),
    ('{"t": -1, "hex": "00"}', '"t" must be seconds'),
    ('{"t": true, "hex": "00"}', 'numeric "t"'),
    ('{"dir": "out", "hex": "", "t": 1.0}', '"hex" is empty'),
])
def test_damaged_take_lines_name_the_line(tmp_path, line, why):
    path = tmp_path / "take.jsonl"
    path.write_text(f"{HEADER}\n{line}\n" + '{"t": 2.0, "hex": "00"}\n')
    with pytest.raises(SensorError, match=why) as caught:
        read_take(path)
    assert f"{path}:2" in str(caught.value)


@pytest.mark.parametrize("field, why", [
    ('"vendor_id": "zz"', "vendor_id must be 1 to 4 hex digits"),
    ('"product_id": 774', "product_id must be 1 to 4 hex digits"),
    ('"baud": "fast"', "baud must be a whole number"),
    ('"counts_per_g": "x"', "counts_per_g must be a positive finite number"),
    ('"counts_per_g": -1', "counts_per_g must be a positive"),
    ('"axes": 5', "axes must be a short string"),
])
def test_take_headers_are_checked_before_a_driver_sees_them(tmp_path, field, why):
    path = tmp_path / "take.jsonl"
    path.write_text(HEADER[:-1] + f", {field}}}\n")
    with pytest.raises(SensorError, match=why):
        open_source(f"replay://{path}")


def test_a_returning_sensor_is_back_within_two_seconds(tmp_path):
    """The reader's back-off is capped so that a take that appears is read within 2 s."""
    path = tmp_path / "later.jsonl"
    out: queue.Queue = queue.Queue()
    from appliance.sensors.sources import SensorSource

    class Appearing(SensorSource):  # a real take file that is missing, then there
        def __init__(self):
            self.inner = None

        def open(self):
            if not path.exists():
                raise SensorError("not there yet")
            self.inner = self.inner or open_source(f"replay://{path}")
            self.inner.open()

        def read(self, timeout):
            return self.inner.read(timeout)

        def close(self):
            if self.inner:
                self.inner.close()

        def shutdown(self):
            if self.inner:
                self.inner.shutdown()

        def describe(self):
            return "appearing take"

    reader = SensorReader(Appearing(), out)
    reader.start()
    try:
        time.sleep(4.0)  # long enough for the old back-off (doubling to 8 s) to pass 2 s
        report = b"0,0,1\n".hex()
        path.write_text(SERIAL + "\n" + "".join(f'{{"t": {k / 100}, "hex": "{report}"}}\n' for k in range(200)))
        appeared = time.monotonic()
        while reader.state != "connected":
            assert time.monotonic() - appeared < 2.0, reader.state
            time.sleep(0.02)
    finally:
        reader.stop()


@pytest.mark.parametrize("text, why", [
    ("[audio]\nlatency = " + "9" * 400, "400-digit number"),
    ("[audio]\nlatency = " + "9" * 5000, "not a config"),
    ("[engine]\nrecent_count = inf", "expected a finite number, got inf"),
    ("[engine]\nshortlist = -inf", "expected a finite number"),
    ("[display]\nwidth = nan", "expected a finite number"),
    ('[song]\ndatabase = "/tmp/a\\u0000b.dbx"', "cannot contain a NUL"),
    ("[song]\nplaylist = " + "[" * 5000 + "]" * 5000, "nested too deeply"),
    ("[sensor]\nurl = [[[[1]]]]", "entry 1"),
])
def test_config_values_that_would_escape_are_config_errors(text, why):
    with pytest.raises(ConfigError, match=why):
        parse_config(text, "box.toml")


def test_runtime_settings_of_any_shape_are_config_errors():
    for key, raw in (("engine.recent_count", float("inf")), ("audio.volume", 10**400),
                     ("song.database", "a\0b"), ("engine.shortlist", [[[1]]]), ("song.playlist", {"a": 1})):
        with pytest.raises(ConfigError):
            defaults().with_values({key: raw})
    assert parse_setting("song.playlist", "[" * 5000) == "[" * 5000  # read as plain text, then refused


def test_a_line_without_end_is_never_buffered_past_the_limit(tmp_path):
    path = str(tmp_path / "c.sock")
    server = ControlServer(path, lambda: {"song": "s"}).start()
    try:
        with socket.socket(socket.AF_UNIX) as client:
            client.connect(path)
            client.settimeout(10)
            sent = 0
            try:
                while sent < 8 * MAX_LINE:
                    sent += client.send(b"x" * 65536)
            except (BrokenPipeError, ConnectionResetError, TimeoutError):
                pass
            reply = client.makefile("rb").readline()
        assert json.loads(reply) == {"ok": False, "error": f"request longer than {MAX_LINE} bytes"}
        assert send_command(path, {"cmd": "status"})["song"] == "s"  # and the server goes on
    finally:
        server.close()


def test_a_thousand_impatient_clients_are_all_answered(tmp_path):
    path = str(tmp_path / "c.sock")
    server = ControlServer(path, lambda: {"song": "s"}).start()
    replies, errors = [], []

    def one():
        try:
            replies.append(send_command(path, {"cmd": "status"}, timeout=30))
        except Exception as exc:
            errors.append(exc)

    try:
        threads = [threading.Thread(target=one) for _ in range(1000)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        assert not errors and len(replies) == 1000 and all(r["ok"] for r in replies)
    finally:
        server.close()


def test_options_work_before_and_after_every_subcommand(tmp_path, capsys):
    missing = str(tmp_path / "none.sock")
    for argv in (["ctl", "--socket", missing, "--json", "status"], ["ctl", "status", "--socket", missing, "--json"],
                 ["ctl", "--json", "status", "--socket", missing]):
        assert cli.main(argv) == 2
        assert "no control socket at " + missing in json.loads(capsys.readouterr().out)["error"]
    assert cli.main(["ctl", "set", "--timeout", "0.5", "engine.alpha", "1", "--socket", missing]) == 2
    assert "no control socket" in capsys.readouterr().err
