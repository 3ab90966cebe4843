"""``dancebox-build``: the workstation's command line.

Each command group lives in its own module with a ``register(subparsers)`` function; librosa and
scipy are imported inside the handlers, so ``--help`` is instant.
"""

from __future__ import annotations

import argparse
import sys

from appliance.cli import register_modules, run_command

COMMAND_MODULES = (
    "offline_tools.build",        # dancebox-build library | music | db
    "offline_tools.evaluate",     # dancebox-build eval
    "offline_tools.sensor_take",  # dancebox-build sensor-take
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="dancebox-build",
        description="dancebox workstation tools: analyse a motion library and a song, build the song's database")
    register_modules(parser.add_subparsers(dest="command", required=True), COMMAND_MODULES)
    return parser


def main(argv: list[str] | None = None) -> int:
    return run_command(build_parser(), argv)


if __name__ == "__main__":
    sys.exit(main())
