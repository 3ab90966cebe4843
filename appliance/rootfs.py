"""Is the read-only root really in force? Checked at start, shown in status: ``[health] read_only_root``.

With ``install.sh --read-only-root`` the kernel command line carries ``overlayroot=tmpfs:recurse=0``:
the initramfs mounts the SD card's root read-only under a RAM overlay, so staff pulling the plug
cannot corrupt it, while the data partition (``/var/lib/dancebox``, its own mount, which
``recurse=0`` leaves alone) stays writable for songs and state. The ways this silently fails, and
what :func:`check` looks at:

* the initramfs lacks the overlayroot hook (the package missing, or no initramfs at all): the
  parameter is on the command line, but ``/`` is still the SD card's ext4, read-write;
* the data folder is not a partition of its own: under the overlay, songs deployed there live in
  RAM and are gone at the next power cut;
* the data partition is mounted read-only (a failed fsck, a wrong fstab line).
"""

from __future__ import annotations

import os
import tempfile
from typing import Any

DATA_DIR = "/var/lib/dancebox"


def parse_mounts(text: str) -> list[tuple[str, str, str, set[str]]]:
    """``/proc/mounts`` text -> ``[(device, mount point, type, options), ...]``, in mount order."""
    out = []
    for line in text.splitlines():
        fields = line.split()
        if len(fields) >= 4:
            point = fields[1].replace("\\040", " ")
            out.append((fields[0], point, fields[2], set(fields[3].split(","))))
    return out


def mount_of(path: str, mounts: list[tuple[str, str, str, set[str]]]) -> tuple[str, str, str, set[str]] | None:
    """The mount `path` lives on (the longest mount point that contains it, the last one mounted)."""
    best = None
    path = os.path.normpath(path)
    for entry in mounts:
        point = entry[1]
        if path == point or path.startswith(point.rstrip("/") + "/") or point == "/":
            if best is None or len(point) >= len(best[1]):
                best = entry
    return best


def overlay_requested(cmdline: str) -> bool:
    """The kernel was asked for an overlay root (``overlayroot=`` other than ``disabled``)."""
    for token in cmdline.split():
        if token.startswith("overlayroot="):
            return token.split("=", 1)[1] not in ("", "disabled")
    return False


def check(expect: str = "auto", *, data_dir: str = DATA_DIR, proc_root: str = "/proc") -> dict[str, Any]:
    """The read-only root's state.

    Parameters
    ----------
    expect : str
        ``"auto"``: expected when the command line asks for it; ``"yes"``: always; ``"no"``: never.

    Returns
    -------
    dict
        ``configured``, ``active`` (bools), ``data_mount`` (mount point of `data_dir`),
        ``data_writable`` (bool or None when the folder does not exist), ``problems`` (list of str).
    """
    cmdline = _read(os.path.join(proc_root, "cmdline"))
    mounts = parse_mounts(_read(os.path.join(proc_root, "mounts")))
    requested = overlay_requested(cmdline)
    configured = expect == "yes" or (expect == "auto" and requested)
    root = mount_of("/", mounts)
    active = bool(root and root[2] == "overlay")
    data = mount_of(data_dir, mounts)
    writable = _writable(data_dir) if os.path.isdir(data_dir) else None
    problems = []
    if configured and not active:
        problems.append("read-only root configured but NOT active: / is "
                        f"{root[2] if root else 'unknown'} (is the overlayroot package in the initramfs?)")
    if active and (data is None or data[2] in ("overlay", "tmpfs")):
        problems.append(f"{data_dir} is on the RAM overlay: songs deployed there are lost at power off "
                        "(give it its own partition, see docs/installing.md)")
    if writable is False:
        problems.append(f"{data_dir} is not writable" + (" (mounted read-only)" if data and "ro" in data[3] else ""))
    return {"configured": configured, "requested": requested, "active": active,
            "data_mount": data[1] if data else None, "data_writable": writable, "problems": problems}


def _writable(folder: str) -> bool:
    try:
        with tempfile.NamedTemporaryFile(dir=folder, prefix=".dancebox-probe-"):
            return True
    except OSError:
        return False


def _read(path: str) -> str:
    try:
        with open(path) as handle:
            return handle.read()
    except OSError:
        return ""
