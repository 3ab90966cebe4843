"""`dancebox sensor record|dump`: record a device into a take, or print what a source reads.

    dancebox sensor record --source hid://057e:0306 --out take.jsonl [--seconds 60]
    dancebox sensor dump --source serial:///dev/ttyUSB0?protocol=line [--count 100] [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from appliance.errors import SensorError
from appliance.sensors.recording import TakeWriter
from appliance.sensors.samples import Sample
from appliance.sensors.sources import open_source


def register(subparsers: argparse._SubParsersAction) -> None:
    sensor = subparsers.add_parser("sensor", help="record or inspect an accelerometer source")
    actions = sensor.add_subparsers(dest="sensor_command", required=True)

    record = actions.add_parser("record", help="record a device's reports into a take (.jsonl)")
    record.add_argument("--source", required=True, help="sensor URL, e.g. hid://057e:0306")
    record.add_argument("--out", required=True, help="take file to write")
    record.add_argument("--seconds", type=float, help="stop after this long (default: Ctrl-C)")
    record.add_argument("--json", action="store_true", help="print a JSON summary at the end")
    record.set_defaults(handler=_record)

    dump = actions.add_parser("dump", help="print decoded samples (t, ax, ay, az in g) and buttons")
    dump.add_argument("--source", required=True, help="sensor URL, e.g. replay://take.jsonl")
    dump.add_argument("--count", type=int, help="stop after this many samples")
    dump.add_argument("--seconds", type=float, help="stop after this long")
    dump.add_argument("--json", action="store_true", help="one JSON object per line")
    dump.set_defaults(handler=_dump)


def _open_with_patience(source, deadline: float | None) -> None:
    """Open, retrying while the device is away (the user may still be pairing it)."""
    first = True
    while True:
        try:
            source.open()
            return
        except SensorError as exc:
            if deadline is not None and time.monotonic() > deadline:
                raise
            if first:
                # The whole message: for a Wii Remote it says how to pair one.
                print(f"waiting for {source.describe()} (Ctrl-C to stop): {exc}", file=sys.stderr)
                first = False
            time.sleep(0.5)


def _pump(source, until, on_events) -> None:
    """Read until `until()` says stop; reconnect when the device goes away."""
    while not until():
        try:
            events = source.read(0.1)
        except SensorError as exc:
            print(str(exc).splitlines()[0], file=sys.stderr)
            _open_with_patience(source, None)
            continue
        on_events(events)
        if not events and source.finished:
            return


def _record(args: argparse.Namespace) -> int:
    source = open_source(args.source)
    writer = TakeWriter(args.out, source.take_header())
    source.recorder = writer
    end = None if args.seconds is None else time.monotonic() + args.seconds
    counts = {"samples": 0, "buttons": 0}

    def count(events):
        for e in events:
            counts["samples" if isinstance(e, Sample) else "buttons"] += 1

    try:
        _open_with_patience(source, end)
        _pump(source, lambda: end is not None and time.monotonic() >= end, count)
    except KeyboardInterrupt:
        pass
    finally:
        source.shutdown()
        writer.close()
    summary = {"ok": True, "out": args.out, "reports": writer.count, **counts}
    print(json.dumps(summary) if args.json else
          f"{args.out}: {writer.count} reports, {counts['samples']} samples, "
          f"{counts['buttons']} button events", file=sys.stdout)
    return 0


def _format(event, as_json: bool) -> str:
    if isinstance(event, Sample):
        if as_json:
            return json.dumps({"t": round(event.t, 6), "ax": round(event.ax, 5),
                               "ay": round(event.ay, 5), "az": round(event.az, 5)})
        return f"{event.t:10.4f} {event.ax:+8.4f} {event.ay:+8.4f} {event.az:+8.4f}"
    if as_json:
        return json.dumps({"t": round(event.t, 6), "button": event.button,
                           "pressed": event.pressed})
    return f"{event.t:10.4f} button {event.button} {'pressed' if event.pressed else 'released'}"


def _dump(args: argparse.Namespace) -> int:
    source = open_source(args.source)
    end = None if args.seconds is None else time.monotonic() + args.seconds
    seen = {"samples": 0}

    def show(events):
        for e in events:
            if args.count is not None and seen["samples"] >= args.count:
                return
            print(_format(e, args.json), flush=True)
            if isinstance(e, Sample):
                seen["samples"] += 1

    def done():
        return ((args.count is not None and seen["samples"] >= args.count)
                or (end is not None and time.monotonic() >= end))

    try:
        _open_with_patience(source, end)
        _pump(source, done, show)
    except KeyboardInterrupt:
        pass
    except BrokenPipeError:  # `| head` closed the pipe: that is a normal end
        pass
    finally:
        source.shutdown()
    return 0
