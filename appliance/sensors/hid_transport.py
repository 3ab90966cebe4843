"""Opening HID devices through hidapi, and saying clearly what to do when no remote is there.

The PyPI `hidapi` wheel ships two modules with one interface: `hid` (libusb backend: USB only)
and `hidraw` (Linux /dev/hidraw*: USB and Bluetooth). A Wii Remote is a Bluetooth device, so on
Linux it is only visible through `hidraw`; `hid` is the fallback elsewhere (macOS, Windows).
Imported lazily: the box starts without hidapi when no HID source is configured.
"""

from __future__ import annotations

import importlib
import os
from typing import Any, Callable

from appliance.errors import SensorError
from appliance.sensors.wiimote import NINTENDO_VENDOR_ID, WIIMOTE_PRODUCT_IDS

PAIRING_HELP = """\
No Wii Remote is connected. To pair one (once; afterwards pressing any button reconnects it):
  1. bluetoothctl power on; bluetoothctl agent NoInputNoOutput; bluetoothctl scan on
  2. press the red SYNC button under the battery cover (or hold 1+2): the LEDs blink
  3. bluetoothctl pair <address of 'Nintendo RVL-CNT-01'>; bluetoothctl trust <address>;
     bluetoothctl connect <address>   (within the ~20 s the LEDs blink)
  4. a /dev/hidrawN node appears; the user running dancebox needs read/write on it
     (the udev rule in deploy/ gives it to the 'dancebox' group, mode 0660, and names it
     /dev/dancebox-wiimote).
If the kernel's hid-wiimote driver is loaded it also drives the remote; see docs/sensors.md."""


def hid_backend(prefer: tuple[str, ...] = ("hidraw", "hid")) -> Any:
    """The first importable hidapi module of `prefer` (each has `device()` and `enumerate()`)."""
    problems = []
    for name in prefer:
        try:
            return importlib.import_module(name)
        except ImportError as exc:
            problems.append(f"{name}: {exc}")
    raise SensorError("hidapi is not installed (pip install hidapi); tried " + "; ".join(problems))


def enumerate_remotes(backend: Any = None) -> list[dict]:
    """Connected Wii Remotes as hidapi's enumerate() dicts (path, vendor_id, product_id, ...)."""
    backend = backend or hid_backend()
    found = []
    for pid in WIIMOTE_PRODUCT_IDS:
        found.extend(backend.enumerate(NINTENDO_VENDOR_ID, pid))
    return found


def open_hid(vendor_id: int, product_id: int, device_factory: Callable[[], Any] | None = None):
    """Open the first device with these ids; SensorError with pairing help when there is none."""
    factory = device_factory or hid_backend().device
    device = factory()
    try:
        device.open(vendor_id, product_id)
    except (OSError, ValueError) as exc:
        hint = PAIRING_HELP if vendor_id == NINTENDO_VENDOR_ID else (
            "is it plugged in, and may this user open /dev/hidraw*?")
        raise SensorError(f"cannot open HID device {vendor_id:04x}:{product_id:04x} "
                          f"({exc}).\n{hint}") from exc
    return device


def open_hidraw_path(path: str, device_factory: Callable[[], Any] | None = None):
    """Open a device by its hidraw node (`/dev/hidraw3`)."""
    if device_factory is None:
        if not os.path.exists(path):
            raise SensorError(f"{path} does not exist: the remote is not connected.\n"
                              f"{PAIRING_HELP}")
        if not os.access(path, os.R_OK | os.W_OK):
            raise SensorError(f"{path}: permission denied; add the user to the group owning it "
                              "(see deploy/ udev rule) or run as that group")
        device_factory = hid_backend(("hidraw",)).device
    device = device_factory()
    try:
        device.open_path(path.encode() if isinstance(path, str) else path)
    except (OSError, ValueError) as exc:
        raise SensorError(f"cannot open {path} ({exc}): the remote may have just "
                          f"disconnected") from exc
    return device
