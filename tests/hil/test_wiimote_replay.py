"""Hardware in the loop: the real Wii Remote driver, from open to samples, over a replayed remote
that goes out of range and comes back, through the reconnecting reader thread."""

from __future__ import annotations

import queue
from pathlib import Path

import numpy as np
import pytest

from appliance.sensors import ButtonEvent, Sample, SensorReader, SensorState, take_samples
from appliance.sensors import wiimote as wm
from appliance.sensors.recording import read_take
from appliance.sensors.replay import ReplayRemote

pytestmark = pytest.mark.hil
TAKE = Path(__file__).resolve().parent.parent / "data" / "wiimote_wrist_gap.jsonl"
GAP = (2.0, 2.6)  # as generated: sensor-take ... --gap 2.0-2.6 --press A@0.5 --press home@3.2


def _drain(q: queue.Queue, until_state: str, timeout: float = 20.0) -> list:
    items = []
    while True:
        item = q.get(timeout=timeout)
        items.append(item)
        if isinstance(item, SensorState) and item.state == until_state:
            return items


def test_driver_streams_through_a_gap_and_buttons_reach_the_queue():
    q: queue.Queue = queue.Queue()
    reader = SensorReader(f"replay://{TAKE}?speed=4", q, backoff=(0.02, 0.1), read_timeout=0.05)
    reader.start()
    try:
        items = _drain(q, "finished")
    finally:
        reader.stop()
    states = [i.state for i in items if isinstance(i, SensorState)]
    assert states[:2] == ["connecting", "connected"]
    assert "waiting" in states and states.count("connected") >= 2
    assert states[-1] == "finished"
    assert reader.reconnects >= 1

    samples = np.array([s for s in items if isinstance(s, Sample)])
    t = samples[:, 0]
    assert np.all(np.diff(t) > 0)
    assert not np.any((t > GAP[0]) & (t < GAP[1])), "samples while the remote was away"
    assert t.min() < 0.1 and t.max() > 4.3  # before the gap, and after it to the end
    # The same samples as the offline decoder: nothing lost, nothing invented.
    offline = take_samples(TAKE)
    assert samples.shape == offline.shape
    assert np.allclose(samples, offline)

    buttons = [(b.button, b.pressed) for b in items if isinstance(b, ButtonEvent)]
    assert buttons == [("A", True), ("A", False), ("home", True), ("home", False)]


def test_a_remote_streams_nothing_until_its_mode_is_set_again_after_a_status_report():
    """The replay enforces what a real remote does; a driver that forgets the mode would starve."""
    take = read_take(TAKE)
    remote = ReplayRemote(take, speed=0)
    device = remote.device()
    device.open(0x057E, 0x0306)
    # A careless host: the start-up writes, but no mode write after the unsolicited status.
    for report in (wm.leds_report(1), wm.status_request(), wm.read_memory_request(0x16, 10),
                   wm.mode_report(), wm.mode_report()):
        device.write(report)
    times = []
    for _ in range(2000):
        try:
            data = bytes(device.read(32, 10))
        except OSError:  # the gap: reconnect with the same careless start-up
            device = remote.device()
            device.open(0x057E, 0x0306)
            for report in (wm.leds_report(1), wm.status_request(),
                           wm.read_memory_request(0x16, 10), wm.mode_report(), wm.mode_report()):
                device.write(report)
            continue
        if data and data[0] == 0x31:
            times.append(remote.last_time)
    status_time = 3.6
    assert times and max(times) < status_time + 0.02
    assert remote.finished is False


def test_driver_against_the_hidapi_device_interface():
    """The replayed device answers hidapi's calls the way hidapi does."""
    remote = ReplayRemote(read_take(TAKE), speed=0)
    device = remote.device()
    with pytest.raises(OSError):
        device.open(0x057E, 0x9999)
    with pytest.raises(ValueError):
        device.read(32, 0)
    device.open(0x057E, 0x0306)
    assert device.get_manufacturer_string() == "Nintendo"
    assert device.write(wm.leds_report(1)) == 2
    driver = wm.WiimoteDriver(device, lambda: remote.last_time)
    driver.start()
    assert driver.calibration_source == "eeprom 0x0016"
    assert driver.status is not None and driver.status.battery > 0
    events = driver.read(0.1)
    assert events and isinstance(events[0], Sample)
