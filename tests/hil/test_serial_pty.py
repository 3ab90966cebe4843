"""Hardware in the loop for serial IMUs: takes played into a real pseudo-terminal, read with
pyserial by the real source, through an unplug (the pty closed) and a replug (a new pty)."""

from __future__ import annotations

import os
import pty
import queue
import tty
from pathlib import Path

import numpy as np
import pytest

from appliance.errors import SensorError
from appliance.sensors import Sample, SensorReader, SensorState, take_samples
from appliance.sensors import witmotion as wit
from appliance.sensors.sources import SerialSource

pytestmark = pytest.mark.hil
DATA = Path(__file__).resolve().parent.parent / "data"
GAP = (1.0, 1.4)  # as generated: sensor-take ... --gap 1.0-1.4


def _drain(q: queue.Queue, until_state: str, timeout: float = 20.0) -> list:
    items = []
    while True:
        item = q.get(timeout=timeout)
        items.append(item)
        if isinstance(item, SensorState) and item.state == until_state:
            return items


@pytest.mark.parametrize("take", ["witmotion_wrist_gap.jsonl", "line_wrist_gap.jsonl"])
@pytest.mark.parametrize("speed", [0, 4])
def test_serial_take_through_unplug_and_replug(take, speed):
    q: queue.Queue = queue.Queue()
    reader = SensorReader(f"replay://{DATA / take}?speed={speed}", q, backoff=(0.02, 0.1),
                          read_timeout=0.05)
    reader.start()
    try:
        items = _drain(q, "finished")
    finally:
        reader.stop()
    states = [i.state for i in items if isinstance(i, SensorState)]
    assert states[:2] == ["connecting", "connected"]
    assert "waiting" in states and states.count("connected") >= 2, states
    samples = np.array([s for s in items if isinstance(s, Sample)])
    t = samples[:, 0]
    assert not np.any((t > GAP[0] + 0.011) & (t < GAP[1]))
    assert t.min() < 0.1 and t.max() > 2.3
    offline = take_samples(DATA / take)
    if speed == 0:  # lock-step: every byte, stamped with the take's times
        assert samples.shape == offline.shape
        assert np.allclose(samples, offline)
    else:  # real time: bytes sent while the port was being reopened are lost, as on a real adapter
        assert 0.8 * len(offline) <= len(samples) <= len(offline)
        assert np.isin(samples[:, 1], offline[:, 1]).all()


def test_pyserial_source_on_a_bare_pty_sees_the_unplug():
    master, slave = pty.openpty()
    tty.setraw(slave)
    source = SerialSource(os.ttyname(slave), baud=115200, protocol="witmotion")
    source.open()
    try:
        os.write(master, b"\x00\x13" + wit.accel_packet(0.0, -1.0, 0.25) + wit.accel_packet(1, 1, 1))
        got = []
        while len(got) < 2:
            got += source.read(2.0)
        assert [(s.ax, s.ay, s.az) for s in got] == [(0.0, -1.0, 0.25), (1.0, 1.0, 1.0)]
        assert source.read(0.05) == []
        os.close(slave)
        os.close(master)  # the adapter is pulled
        with pytest.raises(SensorError, match="unplugged"):
            for _ in range(100):
                source.read(0.05)
    finally:
        source.close()
