"""``dancebox``: the box's command line.

Each command group lives in its own module with a ``register(subparsers)`` function; heavy imports
happen inside the handlers so that ``dancebox --help`` and the daemon start fast.
"""

from __future__ import annotations

import argparse
import copy
import importlib
import json
import sys

from .errors import DanceboxError

# Modules that add command groups; each defines register(subparsers).
COMMAND_MODULES = (
    "appliance.sensors.cli",      # dancebox sensor record|dump
    "appliance.engine.render",    # dancebox render
    "appliance.daemon",           # dancebox run
    "appliance.control",          # dancebox ctl ...
    "appliance.bluetooth",        # dancebox pair
)


def _register_db(subparsers: argparse._SubParsersAction) -> None:
    db = subparsers.add_parser("db", help="inspect and verify song databases")
    actions = db.add_subparsers(dest="db_command", required=True)
    for name, help_text in (("verify", "check a database's checksum and structure"),
                            ("info", "print a database's song, skeleton and sizes")):
        p = actions.add_parser(name, help=help_text)
        p.add_argument("path", help="the .dbx file")
        p.add_argument("--json", action="store_true", help="print one JSON object")
        p.set_defaults(handler=_db_command)


def _db_command(args: argparse.Namespace) -> int:
    from .database import load_database

    summary = load_database(args.path, verify=True).summary()
    summary["ok"] = True
    if args.json:
        print(json.dumps(summary))
    elif args.db_command == "verify":
        print(f"{args.path}: OK (sha256 {summary['sha256']})")
    else:
        for key, value in summary.items():
            if key == "skeleton_mix":
                print(f"{key:30s} " + f"\n{'':30s} ".join(_family_line(name, family) for name, family in value.items()))
            else:
                print(f"{key:30s} {value}")
    return 0


def _family_line(name: str, family: dict) -> str:
    """One source family of ``skeleton_mix`` in words, as the build's summary prints it."""
    how = "retargeted" if family.get("retargeted") else "the database's skeleton"
    return (f"{name}: {family.get('clips', 0)} clips, {float(family.get('seconds', 0.0)) / 60:.1f} min, "
            f"{family.get('candidates', 0)} candidates, {how}")


def register_modules(subparsers: argparse._SubParsersAction, module_names: tuple[str, ...]) -> None:
    """Let each command module that is installed add its commands (a box lacks the workstation's)."""
    for module_name in module_names:
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name is None or not module_name.startswith(exc.name):
                raise  # the module exists but something it imports is missing: say so
            continue
        module.register(subparsers)


def flags_anywhere(parser: argparse.ArgumentParser) -> None:
    """Let each option of a command also be given after its subcommand (``ctl status --json``),
    as systemctl and git allow: the option is copied into every subcommand, where it is only
    set when given, so the one given before the subcommand still counts."""
    for action in parser._actions:
        if not isinstance(action, argparse._SubParsersAction):
            continue
        for child in dict.fromkeys(action.choices.values()):
            have = {flag for a in child._actions for flag in a.option_strings}
            for option in parser._actions:
                if option.option_strings and not have & set(option.option_strings) \
                        and not isinstance(option, argparse._HelpAction):
                    twin = copy.copy(option)
                    twin.default, twin.required = argparse.SUPPRESS, False
                    child._add_action(twin)
            flags_anywhere(child)


def run_command(parser: argparse.ArgumentParser, argv: list[str] | None) -> int:
    """Parse, run the chosen handler, and turn a DanceboxError into one clear line (exit 2)."""
    flags_anywhere(parser)
    args = parser.parse_args(argv)
    try:
        return int(args.handler(args) or 0)
    except DanceboxError as exc:
        if getattr(args, "json", False):
            print(json.dumps({"ok": False, "error": str(exc), "kind": type(exc).__name__}))
        print(f"{parser.prog}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


def build_parser(modules: tuple[str, ...] = COMMAND_MODULES) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="dancebox", description="dancebox: live music-driven dance on a small box")
    subparsers = parser.add_subparsers(dest="command", required=True)
    _register_db(subparsers)
    register_modules(subparsers, modules)
    return parser


def main(argv: list[str] | None = None) -> int:
    words = sys.argv[1:] if argv is None else argv
    # `dancebox ctl` is what scripts poll: registering every command imports the engine (numpy,
    # the motion code), seconds on a Pi and 10-20 s on an emulated box, for a socket round trip.
    modules = ("appliance.control",) if words[:1] == ["ctl"] else COMMAND_MODULES
    return run_command(build_parser(modules), argv)


if __name__ == "__main__":
    sys.exit(main())
