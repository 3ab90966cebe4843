"""The kernel command line a gallery box needs, from its config (run by ``deploy/install.sh``).

Raspberry Pi OS keeps the kernel command line as one line in ``/boot/firmware/cmdline.txt``.
This module sets, and only these, leaving every other parameter as it was:

* ``consoleblank=0``: the text console never blanks the screen after 10 minutes (the dancer is
  drawn through KMS, but a blanked console can leave the output off until a key is pressed);
* ``video=HDMI-A-1:1280x720@60D`` from ``[display] connector``, ``mode``, ``force_on``: a fixed mode
  (a 4K screen makes a Pi render far more pixels than the dance needs) and, with ``D``, the output
  forced on, so a screen or projector switched on after the box gets a picture;
* ``overlayroot=tmpfs:recurse=0`` with ``--read-only-root`` (removed with ``--writable-root``):
  the root file system is read-only under a RAM overlay, the data partition stays writable.

    python -m appliance.bootcmd --config /etc/dancebox/config.toml --cmdline /boot/firmware/cmdline.txt \
        [--read-only-root | --writable-root] [--dry-run]

The file is rewritten atomically (temporary file, fsync, rename), so a power cut leaves the old
line or the new one, never a box that cannot boot.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from .errors import DanceboxError

OVERLAY = "overlayroot=tmpfs:recurse=0"


def edit(cmdline: str, set_params: dict[str, str | None]) -> str:
    """`cmdline` with each ``key`` (``consoleblank``, ``video=HDMI-A-1``, ``overlayroot``) set to
    ``key=value`` (``key:value`` for a ``video=`` connector), or removed when the value is None.

    The first occurrence is replaced in place, later duplicates are dropped, a new one is appended.
    """
    tokens = cmdline.split()
    for key, value in set_params.items():
        prefix = key + (":" if key.startswith("video=") else "=")
        wanted = None if value is None else prefix + value
        out, placed = [], False
        for token in tokens:
            if token.startswith(prefix) or token == key:
                if wanted is not None and not placed:
                    out.append(wanted)
                    placed = True
                continue
            out.append(token)
        if wanted is not None and not placed:
            out.append(wanted)
        tokens = out
    return " ".join(tokens) + "\n"


def screen_params(display: dict[str, Any]) -> dict[str, str | None]:
    """``consoleblank`` and the connector's ``video=`` mode from the ``[display]`` section."""
    params: dict[str, str | None] = {"consoleblank": "0"}
    connector, mode = display.get("connector") or "HDMI-A-1", display.get("mode") or ""
    params[f"video={connector}"] = (mode + ("D" if display.get("force_on", True) else "")) if mode else None
    return params


def plan(cmdline: str, display: dict[str, Any], read_only_root: bool | None) -> str:
    """The new command line; `read_only_root` None leaves overlayroot as it is."""
    params = screen_params(display)
    if read_only_root is not None:
        params["overlayroot"] = OVERLAY.split("=", 1)[1] if read_only_root else None
    return edit(cmdline, params)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m appliance.bootcmd", description=__doc__.splitlines()[0])
    parser.add_argument("--config", default="/etc/dancebox/config.toml")
    parser.add_argument("--cmdline", default="/boot/firmware/cmdline.txt")
    root = parser.add_mutually_exclusive_group()
    root.add_argument("--read-only-root", dest="read_only", action="store_const", const=True, default=None)
    root.add_argument("--writable-root", dest="read_only", action="store_const", const=False)
    parser.add_argument("--dry-run", action="store_true", help="print the new line, change nothing")
    args = parser.parse_args(argv)
    from .atomic import write_atomic
    from .config import load_config

    try:
        display = load_config(args.config, missing_ok=True).section("display")
        with open(args.cmdline) as handle:
            old = handle.read()
    except (DanceboxError, OSError) as exc:
        print(f"bootcmd: {exc}", file=sys.stderr)
        return 2
    if len(old.strip().splitlines()) > 1:
        print(f"bootcmd: {args.cmdline} has more than one line; the kernel reads only the first. "
              "Join them by hand first.", file=sys.stderr)
        return 2
    new = plan(old, display, args.read_only)
    print(f"{args.cmdline}: {new.strip()}")
    if new.split() != old.split() and not args.dry_run:
        write_atomic(args.cmdline, new)
    return 0


if __name__ == "__main__":
    sys.exit(main())
