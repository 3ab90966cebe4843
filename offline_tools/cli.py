"""``dancebox-build``: the workstation's command line.

Each command group lives in its own module with a ``register(subparsers)`` function; librosa and
scipy are imported inside the handlers, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys

from appliance.errors import DanceboxError

COMMAND_MODULES = (
    "offline_tools.build",        # dancebox-build library | music | db
    "offline_tools.evaluate",     # dancebox-build eval
    "offline_tools.sensor_take",  # dancebox-build sensor-take
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dancebox-build",
        description="dancebox workstation tools: analyse a motion library and a song, build the song's database")
    subparsers = parser.add_subparsers(dest="command", required=True)
    for module_name in COMMAND_MODULES:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not module_name.startswith(exc.name):
                raise
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except DanceboxError as exc:
        if getattr(args, "json", False):
            print(json.dumps({"ok": False, "error": str(exc), "kind": type(exc).__name__}))
        print(f"dancebox-build: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
