"""Recorded sensor streams ("takes"): JSON Lines, one header line then one line per report.

See docs/recording-format.md for the format. Plain JSON text: a take can be read, diffed and
written by hand or by any tool; nothing in it is executed when it is loaded.
"""

from __future__ import annotations

import json
import os
from datetime import datetime, timezone
from typing import IO, Iterable, NamedTuple

from appliance.errors import SensorError

FORMAT = "dancebox-sensor-take"
VERSION = 1
TRANSPORTS = ("hid", "serial")
DIRECTIONS = ("in", "out")  # in: device -> host; out: host -> device
EVENTS = ("gone", "back")  # the device went away (read failed) / could be opened again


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
    return header


def _parse_record(obj, where: str, line: int) -> Record:
    if not isinstance(obj, dict) or not isinstance(obj.get("t"), (int, float)):
        raise SensorError(f"{where}: expected an object with a numeric \"t\", got {str(obj)[:80]!r}")
    t = float(obj["t"])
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
    return Record(t, direction, data, None, line)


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
            obj = json.loads(text)
        except json.JSONDecodeError as exc:
            if number == len(lines):  # a recorder killed mid-line: keep what came before
                break
            raise SensorError(f"{where}: not JSON ({exc.msg})") from None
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
