"""Property tests: random and truncated bytes never raise, garbage decodes to nothing, and valid
data after noise is found again."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from appliance.sensors import Sample
from appliance.sensors import wiimote as wm
from appliance.sensors import witmotion as wit
from appliance.sensors.line_protocol import LineParser

settings.register_profile("sensors", max_examples=200, deadline=None)
settings.load_profile("sensors")

g_values = st.floats(min_value=-15.9, max_value=15.9, allow_nan=False)
vectors = st.tuples(g_values, g_values, g_values)


@given(st.lists(st.binary(max_size=40), max_size=30))
def test_wiimote_random_reports_never_raise(reports):
    parser = wm.WiimoteParser()
    for report in reports:
        for event in parser.feed(report):
            assert isinstance(event, (Sample, wm.ButtonEvent))


@given(st.binary(min_size=1, max_size=40).filter(lambda b: b[0] not in wm.REPORT_LENGTHS))
def test_wiimote_unknown_reports_give_nothing(report):
    assert wm.WiimoteParser().feed(report) == []


@given(st.sampled_from(sorted(wm.ACCEL_REPORTS)), st.binary(min_size=21, max_size=21),
       st.integers(min_value=0, max_value=21))
def test_wiimote_truncated_accel_reports_give_no_sample(rid, body, cut):
    report = (bytes([rid]) + body)[:wm.REPORT_LENGTHS[rid] - 1 - cut % wm.REPORT_LENGTHS[rid]]
    assert not [e for e in wm.WiimoteParser().feed(report) if isinstance(e, Sample)]


@given(st.lists(st.binary(max_size=30), max_size=10), st.integers(0, 1023),
       st.integers(0, 511), st.integers(0, 511))
def test_wiimote_valid_report_after_junk_is_exact(junk, x, y2, z2):
    parser = wm.WiimoteParser(wm.Calibration((512, 512, 512), (612, 612, 612)))
    for report in junk:
        parser.feed(report)
    y, z = y2 * 2, z2 * 2
    from offline_tools.sensor_take import accel_report

    out = parser.feed(accel_report((x, y, z)), t=9.0)
    assert out[-1] == Sample(9.0, (x - 512) / 100, (y - 512) / 100, (z - 512) / 100)


@given(st.binary(max_size=400))
def test_witmotion_random_bytes_never_raise(data):
    parser = wit.WitMotionParser()
    for i in range(0, len(data), 7):
        parser.feed(data[i:i + 7])


@given(st.binary(max_size=400).map(lambda b: b.replace(b"\x55", b"")))
def test_witmotion_garbage_gives_no_samples(data):
    assert wit.WitMotionParser().feed(data) == []


@given(st.binary(max_size=60).map(lambda b: b.replace(b"\x55", b"")), st.lists(vectors, min_size=1,
       max_size=5), st.lists(st.integers(1, 30), max_size=10))
def test_witmotion_packets_after_noise_are_all_found_however_split(noise, values, cuts):
    stream = noise + b"".join(wit.accel_packet(*v) for v in values)
    parser, out, pos = wit.WitMotionParser(), [], 0
    for cut in cuts + [len(stream)]:
        out += parser.feed(stream[pos:pos + cut])
        pos += cut
    out += parser.feed(stream[pos:])
    assert len(out) == len(values)
    for s, v in zip(out, values):
        assert abs(s.ax - v[0]) <= 16 / 32768 and abs(s.az - v[2]) <= 16 / 32768


@given(st.binary(max_size=80), st.lists(vectors, min_size=3, max_size=5))
def test_witmotion_resyncs_after_any_noise(noise, values):
    out = wit.WitMotionParser().feed(noise + b"".join(wit.accel_packet(*v) for v in values))
    last = out[-1]
    assert abs(last.ay - values[-1][1]) <= 16 / 32768


@given(st.binary(max_size=400))
def test_line_random_bytes_never_raise(data):
    parser = LineParser()
    for i in range(0, len(data), 9):
        parser.feed(data[i:i + 9])


@given(st.binary(max_size=300).map(lambda b: bytes(c for c in b if not 0x30 <= c <= 0x39)))
def test_line_garbage_without_digits_gives_no_samples(data):
    assert LineParser().feed(data + b"\n") == []


@given(st.binary(max_size=300), st.lists(vectors, min_size=1, max_size=5))
def test_line_values_after_noise_are_found(noise, values):
    text = b"".join(f"{x!r},{y!r},{z!r}\n".encode() for x, y, z in values)
    out = LineParser().feed(noise + b"\n" + text)
    assert [(s.ax, s.ay, s.az) for s in out[-len(values):]] == [tuple(v) for v in values]
