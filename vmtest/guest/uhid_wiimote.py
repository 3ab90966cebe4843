#!/usr/bin/env python3
"""A Wii Remote at the kernel: a uhid device replaying a recorded take (runs on the box, as root).

    sudo python3 uhid_wiimote.py TAKE.jsonl [--status FILE] [--loop]

Creates /dev/uhid device on the Bluetooth bus with Nintendo's vendor id and the take's product
id, so the kernel's HID core makes a real /dev/hidrawN (and udev applies the box's rule). Output
reports the driver writes are answered as the recording answered them: a status request (0x15)
with the recorded status report (0x20), a memory read (0x17) with the recorded read reply (0x21)
for that address, a reporting mode (0x12) starts the recorded input stream (0x30-0x3f) at its
recorded times, looped. Standard library only: the box has no compiler and no extra packages.
Every second the counts so far are written to --status as JSON, for the test to read.
"""

from __future__ import annotations

import argparse
import json
import os
import select
import struct
import sys
import time

UHID_DATA_MAX = 4096
EVENT_SIZE = 4 + 128 + 64 + 64 + 2 + 2 + 4 * 4 + UHID_DATA_MAX  # struct uhid_event, packed
UHID_DESTROY, UHID_START, UHID_STOP, UHID_OPEN, UHID_CLOSE, UHID_OUTPUT = 1, 2, 3, 4, 5, 6
UHID_GET_REPORT, UHID_GET_REPORT_REPLY, UHID_CREATE2, UHID_INPUT2 = 9, 10, 11, 12
UHID_SET_REPORT, UHID_SET_REPORT_REPLY = 13, 14
BUS_BLUETOOTH = 0x05
NINTENDO = 0x057E
EIO = 5

# Payload bytes after the report id, per report id (the Wii Remote's HID reports).
OUTPUTS = {0x10: 1, 0x11: 1, 0x12: 2, 0x13: 1, 0x14: 1, 0x15: 1, 0x16: 21, 0x17: 6, 0x18: 21,
           0x19: 1, 0x1A: 1}
INPUTS = {0x20: 6, 0x21: 21, 0x22: 4, 0x30: 2, 0x31: 5, 0x32: 10, 0x33: 17, 0x34: 21, 0x35: 21,
          0x36: 21, 0x37: 21, 0x3D: 21, 0x3E: 21, 0x3F: 21}


def report_descriptor() -> bytes:
    """A vendor-defined gamepad collection with every report id at its real length."""
    items = [0x05, 0x01, 0x09, 0x05, 0xA1, 0x01,            # Generic Desktop, Game Pad, Application
             0x06, 0x00, 0xFF, 0x15, 0x00, 0x26, 0xFF, 0x00, 0x75, 0x08]  # vendor page, bytes
    for rid, size in OUTPUTS.items():
        items += [0x85, rid, 0x95, size, 0x09, 0x01, 0x91, 0x02]   # Output (Data,Var,Abs)
    for rid, size in INPUTS.items():
        items += [0x85, rid, 0x95, size, 0x09, 0x01, 0x81, 0x02]   # Input (Data,Var,Abs)
    items.append(0xC0)
    return bytes(items)


def event(kind: int, body: bytes) -> bytes:
    return (struct.pack("<I", kind) + body).ljust(EVENT_SIZE, b"\0")


def create_event(product: int, name: str) -> bytes:
    rd = report_descriptor()
    body = (name.encode()[:127].ljust(128, b"\0") + b"00:1f:32:00:00:01".ljust(64, b"\0")
            + b"00:1f:32:00:00:01".ljust(64, b"\0")
            + struct.pack("<HHIIII", len(rd), BUS_BLUETOOTH, NINTENDO, product, 0x8600, 0) + rd)
    return event(UHID_CREATE2, body)


def in_mode(report: bytes, mode: int) -> bytes:
    """A recorded buttons+accelerometer report (0x31) as the remote sends it in `mode`: 0x30 is
    buttons only, the other modes carry more (extension, IR) that this test does not replay."""
    if mode == 0x30 and report[0] == 0x31:
        return bytes([0x30]) + report[1:3]
    return report


def input_event(report: bytes) -> bytes:
    return event(UHID_INPUT2, struct.pack("<H", len(report)) + report)


class Take:
    """The recording: replies keyed by request, and the timed stream of input reports."""

    def __init__(self, path: str):
        with open(path, encoding="utf-8") as handle:
            lines = [json.loads(line) for line in handle if line.strip()]
        header, records = lines[0], [r for r in lines[1:] if "dir" in r]
        self.product = int(header.get("product_id", "0306"), 16)
        self.name = header.get("device", "Nintendo RVL-CNT-01").split(" (")[0]
        self.status: bytes | None = None
        self.reads: dict[int, bytes] = {}
        self.stream: list[tuple[float, bytes]] = []
        for r in records:
            data = bytes.fromhex(r["hex"])
            if r["dir"] != "in" or not data:
                continue
            if data[0] == 0x20 and self.status is None:
                self.status = data
            elif data[0] == 0x21 and len(data) >= 6:
                self.reads.setdefault(int.from_bytes(data[4:6], "big"), data)
            elif data[0] >= 0x30:
                self.stream.append((float(r["t"]), data))
        if not self.stream:
            raise SystemExit(f"{path}: the take has no input reports (0x30-0x3f) to replay")
        self.period = self.stream[-1][0] - self.stream[0][0] + 0.01


class Remote:
    def __init__(self, take: Take, loop: bool):
        self.take, self.loop = take, loop
        self.fd = os.open("/dev/uhid", os.O_RDWR | os.O_CLOEXEC)
        self.counts: dict[str, int] = {}
        self.outputs: list[str] = []
        self.streaming_since: float | None = None
        self.next_index = 0
        self.sent = 0
        self.opened = 0
        self.mode = 0x31
        os.write(self.fd, create_event(take.product, take.name))

    def count(self, what: str) -> None:
        self.counts[what] = self.counts.get(what, 0) + 1

    def handle_event(self) -> None:
        raw = os.read(self.fd, EVENT_SIZE)
        kind = struct.unpack_from("<I", raw)[0]
        if kind == UHID_OUTPUT:
            size = struct.unpack_from("<H", raw, 4 + UHID_DATA_MAX)[0]
            self.on_output(raw[4:4 + size])
        elif kind in (UHID_GET_REPORT, UHID_SET_REPORT):
            # Not used by a real remote over Bluetooth: refuse at once instead of a 5 s timeout.
            request_id = struct.unpack_from("<I", raw, 4)[0]
            reply = UHID_GET_REPORT_REPLY if kind == UHID_GET_REPORT else UHID_SET_REPORT_REPLY
            os.write(self.fd, event(reply, struct.pack("<IH", request_id, EIO)))
            self.count(f"event{kind}")
        elif kind == UHID_OPEN:
            self.opened += 1
            self.count("open")
        elif kind == UHID_CLOSE:
            self.opened = max(0, self.opened - 1)
            self.count("close")
        else:
            self.count(f"event{kind}")

    def on_output(self, report: bytes) -> None:
        if not report:
            return
        rid = report[0]
        self.count(f"out{rid:02x}")
        self.outputs = (self.outputs + [report.hex()])[-20:]
        if rid == 0x15 and self.take.status is not None:
            self.send(self.take.status)
        elif rid == 0x17 and len(report) >= 7:
            # 0x17 space, 24-bit address, 16-bit size; the reply carries the low 16 address bits.
            address = int.from_bytes(report[3:5], "big")
            reply = self.take.reads.get(address)
            if reply is None:   # the recording never read there: error 8 (no such address)
                reply = bytes([0x21, 0, 0, 0x08, report[3], report[4]]) + bytes(16)
            self.send(reply)
        elif rid == 0x12 and len(report) >= 3:
            # A real remote streams in the mode last asked for, whoever asked (hid-wiimote too).
            self.mode = report[2]
            self.count(f"mode{self.mode:02x}")
            if self.streaming_since is None:
                self.streaming_since = time.monotonic()
                self.next_index = 0

    def send(self, report: bytes) -> None:
        os.write(self.fd, input_event(report))
        self.sent += 1
        self.count(f"in{report[0]:02x}")

    def due_reports(self, now: float) -> float:
        """Send the stream reports whose time has come; seconds until the next one."""
        if self.streaming_since is None:
            return 0.5
        stream, period = self.take.stream, self.take.period
        t0 = stream[0][0]
        while True:
            lap, i = divmod(self.next_index, len(stream))
            if lap and not self.loop:
                return 0.5
            when = self.streaming_since + lap * period + stream[i][0] - t0
            if when > now:
                return when - now
            self.send(in_mode(stream[i][1], self.mode))
            self.next_index += 1

    def status(self) -> dict:
        return {"counts": self.counts, "sent": self.sent, "opened": self.opened,
                "streaming": self.streaming_since is not None, "last_outputs": self.outputs}

    def close(self) -> None:
        os.write(self.fd, event(UHID_DESTROY, b""))
        os.close(self.fd)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("take")
    parser.add_argument("--status", help="JSON file the counts are written to every second")
    parser.add_argument("--loop", action="store_true", help="replay the stream over and over")
    parser.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: never)")
    args = parser.parse_args(argv)
    remote = Remote(Take(args.take), args.loop)
    started = last_status = time.monotonic()
    try:
        while not args.seconds or time.monotonic() - started < args.seconds:
            wait = remote.due_reports(time.monotonic())
            ready, _, _ = select.select([remote.fd], [], [], min(wait, 0.5))
            if ready:
                remote.handle_event()
            now = time.monotonic()
            if args.status and now - last_status >= 1.0:
                last_status = now
                tmp = args.status + ".tmp"
                with open(tmp, "w", encoding="utf-8") as handle:
                    json.dump(remote.status(), handle)
                os.replace(tmp, args.status)
    except KeyboardInterrupt:
        pass
    finally:
        remote.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
