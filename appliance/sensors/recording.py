"""Recorded sensor streams ("takes"): JSON Lines, one header line then one line per report.

See docs/recording-format.md for the format. Plain JSON text: a take can be read, diffed and
written by hand or by any tool; nothing in it is executed when it is loaded.
"""

from __future__ import annotations

import json
import math
import os
import re
from datetime import datetime, timezone
from typing import IO, Iterable, NamedTuple

from appliance.errors import SensorError

FORMAT = "dancebox-sensor-take"
VERSION = 1
TRANSPORTS = ("hid", "serial")
DIRECTIONS = ("in", "out")  # in: device -> host; out: host -> device
EVENTS = ("gone", "back")  # the device went away (read failed) / could be opened again
MAX_T = 1e7  # seconds: a take longer than about four months is a damaged time stamp
MAX_LINE_CHARS = 1 << 20  # a take line longer than this is not a report (one HID report is 22 bytes)


class Record(NamedTuple):
    """One line of a take: bytes in a direction at time t, or a link event (then data is b"")."""

    t: float
    dir: str | None
    data: bytes
    event: str | None = None
    line: int = 0  # line number in the file, for messages


class Take(NamedTuple):
    header: dict
    records: list[Record]
    path: str = "<memory>"

    @property
    def duration(self) -> float:
        return self.records[-1].t if self.records else 0.0


def make_header(transport: str, **fields) -> dict:
    """A header dict: `transport` plus whatever describes the device (ids, baud, protocol...)."""
    if transport not in TRANSPORTS:
        raise SensorError(f"take transport must be one of {TRANSPORTS}, not {transport!r}")
    header = {"format": FORMAT, "version": VERSION, "transport": transport,
              "created": datetime.now(timezone.utc).isoformat(timespec="seconds")}
    header.update({k: v for k, v in fields.items() if v is not None})
    return header


def _check_header(header, where: str) -> dict:
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise SensorError(f"{where}: expected a sensor take header "
                          f'{{"format": "{FORMAT}", ...}}, got {str(header)[:80]!r}')
    if header.get("version") != VERSION:
        raise SensorError(f"{where}: take format version {header.get('version')!r} is not "
                          f"supported (this build reads version {VERSION})")
    if header.get("transport") not in TRANSPORTS:
        raise SensorError(f"{where}: transport must be one of {TRANSPORTS}, "
                          f"got {header.get('transport')!r}")
    for key, check in _HEADER_FIELDS.items():
        if key in header and header[key] is not None:
            why = check(header[key])
            if why:
                raise SensorError(f"{where}: header {key} {why}, got {str(header[key])[:40]!r}")
    return header


def _hex_id(value) -> str | None:
    if isinstance(value, str) and re.fullmatch(r"[0-9a-fA-F]{1,4}", value):
        return None
    return "must be 1 to 4 hex digits (a USB id such as \"057e\")"


def _whole(low: int, high: int):
    def check(value) -> str | None:
        if isinstance(value, int) and not isinstance(value, bool) and low <= value <= high:
            return None
        return f"must be a whole number in [{low}, {high}]"
    return check


def _positive(value) -> str | None:
    if isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value) \
            and 0 < value < 1e9:
        return None
    return "must be a positive finite number"


def _text(value) -> str | None:
    return None if isinstance(value, str) and len(value) < 256 else "must be a short string"


# Header fields the replay feeds to the drivers: checked here, so a typo is a clear error naming
# the take rather than a ValueError deep inside a source.
_HEADER_FIELDS = {"vendor_id": _hex_id, "product_id": _hex_id, "baud": _whole(50, 4_000_000),
                  "counts_per_g": _positive, "axes": _text, "protocol": _text, "units": _text}


def _parse_record(obj, where: str, line: int) -> Record:
    if not isinstance(obj, dict) or isinstance(obj.get("t"), bool) or not isinstance(obj.get("t"), (int, float)):
        raise SensorError(f"{where}: expected an object with a numeric \"t\", got {str(obj)[:80]!r}")
    t = float(obj["t"])
    if not 0.0 <= t <= MAX_T:
        raise SensorError(f"{where}: \"t\" must be seconds in [0, {MAX_T:g}], got {obj['t']!r}")
    if "event" in obj:
        if obj["event"] not in EVENTS:
            raise SensorError(f"{where}: event must be one of {EVENTS}, got {obj['event']!r}")
        return Record(t, None, b"", obj["event"], line)
    direction = obj.get("dir", "in")
    if direction not in DIRECTIONS:
        raise SensorError(f"{where}: dir must be one of {DIRECTIONS}, got {direction!r}")
    try:
        data = bytes.fromhex(obj["hex"])
    except (KeyError, TypeError, ValueError):
        raise SensorError(f"{where}: expected \"hex\" with an even number of hex digits, "
                          f"got {str(obj.get('hex'))[:40]!r}") from None
    if not data:
        raise SensorError(f"{where}: \"hex\" is empty: a report has at least one byte")
    return Record(t, direction, data, None, line)


def _refuse_constant(name: str):
    raise ValueError(f"{name} is not a number a take may hold")


def _loads(text: str):
    """json.loads for one untrusted line: bounded length and nesting, no NaN or Infinity."""
    if len(text) > MAX_LINE_CHARS:
        raise ValueError(f"line of {len(text)} characters, longer than {MAX_LINE_CHARS}")
    depth = max(text.count("["), text.count("{"))
    if depth > 64 and _nesting(text) > 64:
        raise ValueError("nested more than 64 levels deep")
    return json.loads(text, parse_constant=_refuse_constant)


def _nesting(text: str) -> int:
    """Deepest bracket nesting outside strings (cheap, to refuse before the recursive parser)."""
    depth = deepest = 0
    in_string = escaped = False
    for ch in text:
        if in_string:
            if escaped:
                escaped = False
            elif ch == "\\":
                escaped = True
            elif ch == '"':
                in_string = False
        elif ch == '"':
            in_string = True
        elif ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth -= 1
    return deepest


def read_take(path: str | os.PathLike) -> Take:
    """Load a take; a damaged line raises SensorError naming file:line and what was wrong."""
    path = os.fspath(path)
    try:
        with open(path, encoding="utf-8") as f:
            lines = f.readlines()
    except OSError as exc:
        raise SensorError(f"{path}: cannot read the take ({exc.strerror or exc})") from exc
    except UnicodeDecodeError:
        raise SensorError(f"{path}: not a text file; a take is JSON Lines") from None
    header = None
    records: list[Record] = []
    last_t = float("-inf")
    for number, text in enumerate(lines, start=1):
        if not text.strip():
            continue
        where = f"{path}:{number}"
        try:
            obj = _loads(text)
        except json.JSONDecodeError as exc:
            if number == len(lines):  # a recorder killed mid-line: keep what came before
                break
            raise SensorError(f"{where}: not JSON ({exc.msg})") from None
        except (ValueError, RecursionError) as exc:
            raise SensorError(f"{where}: not a take line ({str(exc)[:120]})") from None
        if header is None:
            header = _check_header(obj, where)
            continue
        record = _parse_record(obj, where, number)
        if record.t < last_t:
            raise SensorError(f"{where}: time goes backwards ({record.t} after {last_t})")
        last_t = record.t
        records.append(record)
    if header is None:
        raise SensorError(f"{path}: empty file, expected a take header line")
    return Take(header, records, path)


class TakeWriter:
    """Writes a take line by line (flushed often, so a killed recorder loses at most a moment)."""

    def __init__(self, path: str | os.PathLike, header: dict):
        self.path = os.fspath(path)
        _check_header(header, self.path)
        try:
            self._file: IO[str] = open(self.path, "w", encoding="utf-8")
        except OSError as exc:
            raise SensorError(f"{self.path}: cannot write the take ({exc.strerror})") from exc
        self._dump(header)
        self.count = 0

    def _dump(self, obj: dict) -> None:
        self._file.write(json.dumps(obj, separators=(",", ":")) + "\n")

    def write(self, t: float, direction: str, data: bytes) -> None:
        self._dump({"t": round(t, 6), "dir": direction, "hex": bytes(data).hex()})
        self.count += 1
        if self.count % 100 == 0:
            self._file.flush()

    def event(self, t: float, event: str, detail: str = "") -> None:
        if event not in EVENTS:
            raise SensorError(f"take event must be one of {EVENTS}, not {event!r}")
        obj = {"t": round(t, 6), "event": event}
        if detail:
            obj["detail"] = detail
        self._dump(obj)
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def write_take(path: str | os.PathLike, header: dict, records: Iterable[Record]) -> None:
    with TakeWriter(path, header) as writer:
        for r in records:
            if r.event:
                writer.event(r.t, r.event)
            else:
                writer.write(r.t, r.dir, r.data)
