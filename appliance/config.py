"""The box's configuration: one TOML file, read against a schema of typed values with ranges.

Every value the daemon reads is declared in :data:`SCHEMA` with its type, range and default, so a
typo or an out-of-range value is found when the file is read, not hours later. Reading collects
every problem before raising one :class:`~appliance.errors.ConfigError` that lists them all, each
with its ``section.key`` and line number; an unknown key gets a "did you mean". Settings changed at
run time (``dancebox ctl set KEY VALUE``) go through the same schema.

Example::

    [song]
    database = "/var/lib/dancebox/songs/current.dbx"
    loop = true

    [engine]
    alpha = 1.5
"""

from __future__ import annotations

import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field, fields
from typing import Any, Iterable

from .engine.settings import EngineSettings
from .errors import ConfigError

DEFAULT_PATH = "/etc/dancebox/config.toml"


# ---------------------------------------------------------------------------------- value types
class Value:
    """A typed config value. `parse` returns the checked Python value or raises ValueError(why)."""

    kind = "value"

    def parse(self, raw: Any) -> Any:
        raise NotImplementedError

    def describe(self) -> str:
        return self.kind


class Boolean(Value):
    kind = "a boolean (true or false)"

    def parse(self, raw: Any) -> bool:
        if isinstance(raw, bool):
            return raw
        raise ValueError(f"expected {self.kind}, got {raw!r}")


class Number(Value):
    """Integer or float with optional inclusive bounds."""

    def __init__(self, minimum: float | None = None, maximum: float | None = None, *, integer: bool = False):
        self.minimum, self.maximum, self.integer = minimum, maximum, integer
        self.kind = "an integer" if integer else "a number"

    def parse(self, raw: Any) -> int | float:
        raw = _finite_number(raw, self.describe())
        if self.integer and not isinstance(raw, int):
            if not float(raw).is_integer():
                raise ValueError(f"expected {self.describe()}, got {raw!r}")
            raw = int(raw)
        if not self.integer:
            raw = float(raw)
        if self.minimum is not None and raw < self.minimum:
            raise ValueError(f"{raw!r} is below the minimum {self.minimum}")
        if self.maximum is not None and raw > self.maximum:
            raise ValueError(f"{raw!r} is above the maximum {self.maximum}")
        return raw

    def describe(self) -> str:
        lo = "" if self.minimum is None else str(self.minimum)
        hi = "" if self.maximum is None else str(self.maximum)
        return self.kind + (f" in [{lo}, {hi}]" if lo or hi else "")


MAX_DIGITS = 30  # no setting needs a longer number; a 400-digit one would overflow a float


def _finite_number(raw: Any, expected: str) -> int | float:
    """`raw` if it is a finite int or float a float can hold; ValueError(why) otherwise."""
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ValueError(f"expected {expected}, got {_short(raw)}")
    if isinstance(raw, int) and abs(raw) >= 10 ** MAX_DIGITS:
        raise ValueError(f"expected {expected}, got a {len(str(abs(raw)))}-digit number")
    if isinstance(raw, float) and not math.isfinite(raw):
        raise ValueError(f"expected a finite number, got {raw!r}")
    return raw


def _short(raw: Any) -> str:
    """repr of an untrusted value, cut short (a config line may hold anything)."""
    try:
        text = repr(raw)
    except (ValueError, RecursionError):  # a huge int or deep nesting: repr itself fails
        text = f"a {type(raw).__name__}"
    return text if len(text) <= 80 else text[:77] + "..."


def Integer(minimum: int | None = None, maximum: int | None = None) -> Number:
    return Number(minimum, maximum, integer=True)


def Float(minimum: float | None = None, maximum: float | None = None) -> Number:
    return Number(minimum, maximum)


class String(Value):
    """Text, optionally one of `choices`; `optional` allows the empty string (= off / automatic)."""

    def __init__(self, choices: Iterable[str] | None = None, *, optional: bool = True):
        self.choices = tuple(choices) if choices is not None else None
        self.optional = optional
        self.kind = "a string"

    def parse(self, raw: Any) -> str:
        if not isinstance(raw, str):
            raise ValueError(f"expected {self.describe()}, got {_short(raw)}")
        if self.choices is not None and raw not in self.choices:
            near = difflib.get_close_matches(raw, self.choices, n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else ""
            raise ValueError(f"{raw!r} is not one of {', '.join(map(repr, self.choices))}{hint}")
        if not raw and not self.optional:
            raise ValueError("must not be empty")
        return raw

    def describe(self) -> str:
        if self.choices is not None:
            return "one of " + ", ".join(map(repr, self.choices))
        return self.kind


class Path(String):
    """A file system path; ``~`` is expanded; empty means "not set"."""

    def parse(self, raw: Any) -> str:
        text = super().parse(raw)
        if "\0" in text:  # the OS refuses such a path later, with a ValueError nobody expects
            raise ValueError(f"a path cannot contain a NUL character, got {_short(text)}")
        if len(text) > 4096:
            raise ValueError(f"a path of {len(text)} characters is longer than the system allows (4096)")
        return os.path.expanduser(text) if text else text


class SensorUrl(String):
    """A sensor URL (appliance/sensors/sources.py), its kind and options checked when the file is
    read: an unknown kind or a typo in an option is a config error on its line, not a sensor that
    silently never connects."""

    def __init__(self):
        super().__init__(optional=False)
        self.kind = "a sensor URL (hid://, hidraw://, serial://, replay:// or none)"

    def parse(self, raw: Any) -> str:
        from .errors import SensorError
        from .sensors.sources import check_url  # lazily: the sensor code is not needed to read a config

        text = super().parse(raw)
        try:
            check_url(text)
        except SensorError as exc:
            raise ValueError(str(exc)) from None
        return text


class List(Value):
    """A list of `item`; a single item is accepted as a list of one (``url = "hid://..."``)."""

    def __init__(self, item: Value, *, max_length: int = 64):
        self.item, self.max_length = item, max_length
        self.kind = f"a list of {item.describe()}"

    def parse(self, raw: Any) -> list:
        items = raw if isinstance(raw, list) else [raw]
        if len(items) > self.max_length:
            raise ValueError(f"at most {self.max_length} entries, got {len(items)}")
        parsed = []
        for i, item in enumerate(items):
            try:
                parsed.append(self.item.parse(item))
            except ValueError as exc:
                raise ValueError(f"entry {i + 1}: {exc}") from None
        return parsed


class EngineValue(Value):
    """A field of :class:`~appliance.engine.settings.EngineSettings`, checked by the engine's bounds."""

    def __init__(self, name: str):
        self.name = name
        self.kind = f"engine setting {name}"

    def parse(self, raw: Any) -> Any:
        if isinstance(raw, (int, float)) and not isinstance(raw, bool):
            _finite_number(raw, "a number")  # inf or a 400-digit int never reach the engine's int()
        try:
            EngineSettings().updated(**{self.name: raw})
        except (TypeError, ValueError, OverflowError) as exc:
            raise ValueError(f"{type(exc).__name__}: {exc}") from None
        except ConfigError as exc:
            # Only this key's own bounds; clashes with other keys are checked once all are read.
            mine = [p.removeprefix(f"{self.name}: ") for p in exc.problems if p.startswith(f"{self.name}: ")]
            if mine:
                raise ValueError("; ".join(mine)) from None
        return raw


class Matching(String):
    """Text matching a regular expression (empty allowed: "not set")."""

    def __init__(self, pattern: str, example: str):
        super().__init__()
        self.pattern, self.example = re.compile(pattern), example
        self.kind = f"text like {example!r}"

    def parse(self, raw: Any) -> str:
        text = super().parse(raw)
        if text and not self.pattern.fullmatch(text):
            raise ValueError(f"expected {self.kind}, got {raw!r}")
        return text


class Weekly(Value):
    """Times per weekday: "HH:MM" for every day, or a table ``{ mon = "10:00", ... }`` (schedule.py)."""

    kind = 'a time "HH:MM" or a table of weekdays'

    def parse(self, raw: Any) -> dict:
        from .schedule import parse_weekly

        return parse_weekly(raw)


# ---------------------------------------------------------------------------------- the schema
@dataclass(frozen=True)
class Option:
    value: Value
    default: Any
    help: str = ""


O = Option
SCHEMA: dict[str, dict[str, Option]] = {
    "song": {
        "database": O(Path(), "/var/lib/dancebox/songs/current.dbx", "the song database (.dbx) to dance to"),
        "song_file": O(Path(), "", "the song's audio; empty: found beside the database by name"),
        "playlist": O(List(Path()), [], "databases to play in order (overrides database when set)"),
        "loop": O(Boolean(), True, "start the song (or playlist) again when it ends"),
        "autostart": O(Boolean(), True, "play at once; false: wait for the start button"),
        "verify": O(Boolean(), True, "check the database's and the song's SHA-256 on load"),
    },
    "audio": {
        "backend": O(String(("alsa", "null")), "alsa", "alsa: sound card; null: silent wall clock"),
        "device": O(String(), "", "ALSA/PortAudio device name or index; empty: the default"),
        "latency": O(Float(0.005, 1.0), 0.1, "output latency in seconds"),
        "volume": O(Float(0.0, 1.0), 1.0, "playback gain"),
    },
    "display": {
        "backend": O(String(("hdmi", "window", "offscreen", "none")), "hdmi", "where frames go"),
        "width": O(Integer(16, 8192), 1280, "pixels"),
        "height": O(Integer(16, 8192), 720, "pixels"),
        "fps": O(Float(5.0, 240.0), 30.0, "frames per second the main loop aims at"),
        "snapshot_dir": O(Path(), "", "write PNG frames here (empty: none)"),
        "snapshot_every": O(Integer(0, 1_000_000), 0, "a PNG every N frames (0: none)"),
        "snapshot_keep": O(Integer(1, 1_000_000), 1000, "most PNG files kept; older ones are removed"),
        # Read by install.sh into the kernel command line (appliance/bootcmd.py), and by the status.
        "connector": O(Matching(r"[A-Za-z]+(-[A-Za-z])?-\d+", "HDMI-A-1"), "HDMI-A-1", "the KMS output (HDMI-A-2: second port)"),
        "mode": O(Matching(r"\d+x\d+(@\d+(\.\d+)?)?", "1280x720@60"), "", "forced HDMI mode WxH@Hz (empty: the screen's)"),
        "force_on": O(Boolean(), True, "with a mode: the output on even when no screen answers (video=...D)"),
    },
    "sensor": {
        "url": O(List(SensorUrl(), max_length=8), ["hid://057e:0306"],
                 "sensor URL(s): hid://, hidraw://, serial://, replay://, none"),
    },
    # [engine] is filled from the engine's own EngineSettings (one source of truth for its ranges).
    "engine": {},
    "control": {
        "socket": O(Path(), "/run/dancebox/control.sock", "the control socket (empty: none)"),
        "group": O(String(), "dancebox", "group allowed to use the control socket"),
    },
    "buttons": {
        "start": O(String(), "A", "starts the song from the top"),
        "recalibrate": O(String(), "home", "takes the current reading as rest"),
        "gain_up": O(String(), "plus", "raises the user intensity gain"),
        "gain_down": O(String(), "minus", "lowers the user intensity gain"),
    },
    "outputs": {
        "bvh_record": O(Path(), "", "folder for BVH recordings of the live dance (empty: off)"),
        "bvh_seconds": O(Float(1.0, 3600.0), 60.0, "length of one BVH file"),
        "bvh_keep": O(Integer(1, 10_000), 60, "most BVH files kept; older ones are removed"),
        "osc_host": O(String(), "", "send poses over OSC/UDP to this host (empty: off)"),
        "osc_port": O(Integer(1, 65535), 9000, "OSC UDP port"),
        "osc_rate": O(Float(1.0, 240.0), 30.0, "OSC messages per second"),
        "osc_prefix": O(String(), "/dancebox", "OSC address prefix"),
        "osc_format": O(String(("dancebox", "osceleton", "kinectv2", "flat", "vmc"), optional=False), "dancebox",
                        "OSC message layout (appliance/osc_formats.py); vmc defaults to port 39539"),
    },
    "logging": {
        "level": O(String(("debug", "info", "warning", "error")), "info", "log level"),
    },
    # The installation's parts (appliance/installation.py): health, opening hours, OSC show control.
    "health": {
        "check_every_s": O(Float(0.5, 3600.0), 5.0, "how often undervoltage, temperature and memory are read"),
        "memory_limit_mb": O(Float(0.0, 65536.0), 0.0, "restart cleanly between songs past this RSS (0: never)"),
        "read_only_root": O(String(("auto", "yes", "no")), "auto",
                            "expect the overlay root: auto = when the kernel command line asks for it"),
        "data_dir": O(Path(), "/var/lib/dancebox", "songs and state: must stay writable under the overlay"),
    },
    "schedule": {
        "on": O(Weekly(), {}, 'opening time, "HH:MM" or { mon = "10:00", ... } (empty: always open)'),
        "off": O(Weekly(), {}, "closing time per weekday; not after 'on' crosses midnight"),
        "attract_after_s": O(Float(0.0, 86400.0), 0.0, "nobody moved the remote this long: attract loop (0: off)"),
        "attract_intensity": O(Float(0.0, 1.0), 0.15, "the user intensity of the attract loop"),
        "screen_off": O(Boolean(), True, "dark screen outside the hours"),
        "screen_off_command": O(String(), "", "run when the hours end, e.g. \"cec-ctl --to 0 --standby\""),
        "screen_on_command": O(String(), "", "run when the hours begin, e.g. \"cec-ctl --to 0 --image-view-on\""),
    },
    "bluetooth": {
        "reconnect": O(Boolean(), True, "ask BlueZ to connect the paired remotes while none is connected"),
        "reconnect_every_s": O(Float(2.0, 3600.0), 15.0, "how often"),
        "state_file": O(Path(), "/var/lib/dancebox/remotes.json", "the remotes dancebox pair stored"),
    },
    "osc_input": {
        "enabled": O(Boolean(), False, "OSC show control (start, stop, next, intensity, gain)"),
        "bind": O(String(optional=False), "127.0.0.1", "address or interface name (eth0) to listen on"),
        "port": O(Integer(1, 65535), 9001, "UDP port"),
        "prefix": O(String(optional=False), "/dancebox", "address prefix"),
        "allow_from": O(List(String(optional=False)), [], "sender addresses or networks (empty: any)"),
    },
}
SCHEMA["engine"] = {f.name: O(EngineValue(f.name), f.default, "see EngineSettings") for f in fields(EngineSettings)}
SCHEMA["engine"]["seed"] = O(Integer(0, 2**31 - 1), 0, "random seed of the engine's choices")
del O


# ---------------------------------------------------------------------------------- the config
@dataclass
class Config:
    """Checked settings by section: ``config.values["engine"]["alpha"]`` or ``config["engine.alpha"]``.

    Keys left out of the file hold the schema's default; engine keys whose default is None are
    left to the engine's own defaults (see :meth:`engine_settings`).
    """

    values: dict[str, dict[str, Any]]
    path: str | None = None
    mtime: float | None = None
    given: set[str] = field(default_factory=set)  # "section.key" set in the file or at run time

    def __getitem__(self, key: str) -> Any:
        section, name = _split_key(key)
        return self.values[section][name]

    def section(self, name: str) -> dict[str, Any]:
        return dict(self.values[name])

    def engine_settings(self) -> EngineSettings:
        """The [engine] section as the engine's settings (the seed is kept apart)."""
        return EngineSettings.from_mapping({k: v for k, v in self.values["engine"].items() if k != "seed"})

    def with_values(self, updates: dict[str, Any]) -> "Config":
        """A copy with ``{"section.key": raw}`` applied, each checked by the schema.

        Raises
        ------
        ConfigError
            Listing every bad key or value at once; the original is unchanged.
        """
        values = {s: dict(v) for s, v in self.values.items()}
        problems = []
        for key, raw in updates.items():
            try:
                section, name = _split_key(key)
                values[section][name] = SCHEMA[section][name].value.parse(raw)
            except (KeyError, ValueError, TypeError, OverflowError, RecursionError) as exc:
                problems.append(f"{key}: {exc.args[0] if exc.args else exc}")
        problems += _cross_check(values)
        if problems:
            raise ConfigError(problems)
        return Config(values, self.path, self.mtime, self.given | set(updates))

    def changed_sections(self, other: "Config") -> set[str]:
        """Sections whose values differ from `other` (what a reload has to re-apply)."""
        return {s for s in SCHEMA if self.values.get(s) != other.values.get(s)}

    def as_dict(self) -> dict[str, dict[str, Any]]:
        return {s: dict(v) for s, v in self.values.items()}


def defaults() -> Config:
    """The configuration with every key at its default (what a missing file means)."""
    return Config({s: {k: o.default for k, o in opts.items()} for s, opts in SCHEMA.items()})


def _split_key(key: str) -> tuple[str, str]:
    section, dot, name = key.partition(".")
    if not dot or section not in SCHEMA:
        near = difflib.get_close_matches(key, all_keys(), n=1)
        hint = f" (did you mean {near[0]!r}?)" if near else ""
        raise KeyError(f"unknown setting {key!r}: expected section.key{hint}")
    if name not in SCHEMA[section]:
        raise KeyError(_unknown_key_message(section, name))
    return section, name


def _cross_check(values: dict[str, dict[str, Any]]) -> list[str]:
    """Problems between keys (d_min above d_max ...), once every key is fine on its own."""
    from .schedule import check as check_schedule

    engine = {k: v for k, v in values["engine"].items() if k != "seed"}
    try:
        EngineSettings.from_mapping(engine)
    except ConfigError as exc:
        return [f"engine: {p}" for p in exc.problems]
    except (TypeError, ValueError, OverflowError) as exc:  # values each passed alone: say what broke
        return [f"engine: {type(exc).__name__}: {exc}"]
    return check_schedule(values["schedule"])


def all_keys() -> list[str]:
    """Every ``section.key`` the schema knows."""
    return [f"{s}.{k}" for s, opts in SCHEMA.items() for k in opts]


def _unknown_key_message(section: str, name: str) -> str:
    near = difflib.get_close_matches(name, SCHEMA[section], n=1)
    if near:
        hint = f" (did you mean '{section}.{near[0]}'?)"
    else:  # maybe it belongs to another section
        elsewhere = {k.split(".", 1)[1]: k for k in all_keys()}
        near = difflib.get_close_matches(name, elsewhere, n=1)
        hint = f" (did you mean '{elsewhere[near[0]]}'?)" if near else ""
    return f"unknown key {name!r} in section [{section}]{hint}"


# ---------------------------------------------------------------------------------- reading
def load_config(path: str | os.PathLike | None = None, *, missing_ok: bool = False) -> Config:
    """Read and check a TOML config file.

    Parameters
    ----------
    path : str or PathLike, optional
        The file; default ``/etc/dancebox/config.toml``.
    missing_ok : bool
        A missing file gives the defaults instead of an error.

    Raises
    ------
    ConfigError
        The file cannot be read, is not TOML, or has unknown keys, wrong types or values out of
        range: every problem at once, each as ``line N: section.key: why``.
    """
    path = str(path or DEFAULT_PATH)
    try:
        with open(path, "rb") as handle:
            data = handle.read()
        mtime = os.stat(path).st_mtime
    except FileNotFoundError:
        if missing_ok:
            config = defaults()
            config.path = path
            return config
        raise ConfigError("the config file does not exist", path) from None
    except OSError as exc:
        raise ConfigError(f"cannot read the config file: {exc.strerror or exc}", path) from None
    config = parse_config(data.decode("utf-8", errors="replace"), path)
    config.mtime = mtime
    return config


def parse_config(text: str, path: str | None = None) -> Config:
    """Check TOML `text` against the schema; see :func:`load_config`."""
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"not valid TOML: {exc}", path) from None
    except RecursionError:
        raise ConfigError("not a config: arrays or tables nested too deeply for TOML to read", path) from None
    except ValueError as exc:  # e.g. an integer of thousands of digits (Python's int limit)
        raise ConfigError(f"not a config: {str(exc)[:160]}", path) from None
    lines = locate_keys(text)
    config = defaults()
    config.path = path
    problems: list[tuple[int, str]] = []

    def problem(key: str, message: str) -> None:
        line = lines.get(key, lines.get(key.split(".")[0], 0))
        problems.append((line, (f"line {line}: " if line else "") + f"{key}: {message}"))

    for section, table in document.items():
        if section not in SCHEMA:
            near = difflib.get_close_matches(section, SCHEMA, n=1)
            hint = f" (did you mean [{near[0]}]?)" if near else ""
            problem(section, f"unknown section [{section}]{hint}")
            continue
        if not isinstance(table, dict):
            problem(section, f"expected a [{section}] table, got {table!r}")
            continue
        for name, raw in table.items():
            key = f"{section}.{name}"
            if name not in SCHEMA[section]:
                problem(key, _unknown_key_message(section, name))
                continue
            try:
                config.values[section][name] = SCHEMA[section][name].value.parse(raw)
                config.given.add(key)
            except (ValueError, TypeError, OverflowError, RecursionError) as exc:
                problem(key, str(exc) or type(exc).__name__)
    # (on/off already refused on their own: their pairing is not checked again)
    times_refused = any(": schedule.o" in text or text.startswith("schedule.o") for _, text in problems)
    for message in _cross_check(config.values):
        if message.startswith("schedule: "):
            if not times_refused:
                problem("schedule.off", message.removeprefix("schedule: "))
            continue
        first = message.removeprefix("engine: ").split(" ", 1)[0]
        problem(f"engine.{first}" if first in SCHEMA["engine"] else "engine", message.removeprefix("engine: "))
    if problems:
        problems.sort(key=lambda p: p[0])
        raise ConfigError([text for _, text in problems], path)
    return config


_TABLE = re.compile(r"^\s*\[\s*([A-Za-z0-9_.\-\" ]+?)\s*\]")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-\"']+(?:\s*\.\s*[A-Za-z0-9_\-\"']+)*)\s*=")


def locate_keys(text: str) -> dict[str, int]:
    """Line number (1-based) of each ``section.key`` and ``[section]`` in TOML text.

    tomllib gives values without positions, so the text is scanned for table headers and keys;
    lines inside multi-line strings may confuse it, which only affects where a message points.
    """
    found: dict[str, int] = {}
    section = ""
    for number, line in enumerate(text.splitlines(), start=1):
        table = _TABLE.match(line)
        if table and not line.lstrip().startswith("[["):
            section = table.group(1).replace('"', "").replace(" ", "")
            found.setdefault(section, number)
            continue
        key = _KEY.match(line)
        if key:
            name = key.group(1).replace('"', "").replace("'", "").replace(" ", "")
            full = f"{section}.{name}" if section else name
            found.setdefault(full, number)
            found.setdefault(full.split(".")[0], number)
    return found


def parse_setting(key: str, text: str) -> Any:
    """The raw value of ``set KEY VALUE``: TOML syntax if it parses (``0.5``, ``true``, ``["a"]``),
    else the text itself as a string (``hid://057e:0306`` needs no quotes)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except (tomllib.TOMLDecodeError, RecursionError, ValueError):
        return text
