"""Plain text accelerometer lines, as a microcontroller with an MPU-6050 would print them.

One reading per line: three numbers separated by commas, semicolons or whitespace, e.g.
``0.01,-0.02,0.98``. Units are chosen by the source URL: ``g``, ``ms2`` (m/s^2) or ``raw``
(counts, divided by ``counts_per_g``, 16384 for an MPU-6050 at +-2 g). Lines that are not three
numbers (a boot banner, a half line after plugging in) are counted and skipped.
"""

from __future__ import annotations

import math
import re

from appliance.errors import SensorError
from appliance.sensors.samples import Sample

STANDARD_GRAVITY = 9.80665
UNITS = ("g", "ms2", "raw")
MAX_LINE = 256  # a "line" longer than this is noise (wrong baud): drop it

_SEPARATORS = re.compile(r"[,;\s]+")


class LineParser:
    """Byte stream of text lines -> `Sample`s in g. Pure: `feed(data, t)` stamps with `t`."""

    def __init__(self, units: str = "g", counts_per_g: float = 16384.0):
        if units not in UNITS:
            raise SensorError(f"line protocol units must be one of {UNITS}, not {units!r}")
        if not counts_per_g > 0:
            raise SensorError(f"counts_per_g must be positive, not {counts_per_g!r}")
        self.scale = {"g": 1.0, "ms2": 1.0 / STANDARD_GRAVITY, "raw": 1.0 / counts_per_g}[units]
        self._buffer = bytearray()
        self.bad_lines = 0

    def feed(self, data: bytes, t: float = 0.0) -> list[Sample]:
        self._buffer.extend(data)
        *lines, rest = self._buffer.split(b"\n")
        if len(rest) > MAX_LINE:
            rest = b""
            self.bad_lines += 1
        self._buffer = bytearray(rest)
        out = []
        for line in lines:
            values = self.parse_line(line)
            if values is None:
                self.bad_lines += 1
            elif values:
                out.append(Sample(t, *(v * self.scale for v in values)))
        return out

    @staticmethod
    def parse_line(line: bytes) -> tuple[float, float, float] | tuple[()] | None:
        """Three floats; () for an empty line; None for anything else."""
        text = line.decode("ascii", errors="replace").strip()
        if not text:
            return ()
        if len(text) > MAX_LINE:
            return None
        fields = [f for f in _SEPARATORS.split(text) if f]
        if len(fields) != 3:
            return None
        try:
            values = tuple(float(f) for f in fields)
        except ValueError:
            return None
        if not all(math.isfinite(v) for v in values):
            return None
        return values
