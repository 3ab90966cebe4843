"""The config schema: every problem at once with key and line, did-you-mean, ranges, reloads."""

from __future__ import annotations

from pathlib import Path

import pytest

from appliance import config as cfg
from appliance.errors import ConfigError

REPO = Path(__file__).resolve().parent.parent

BAD = """\
# a config with five mistakes
[song]
databse = "/var/lib/dancebox/a.dbx"
loop = "yes"

[display]
backend = "ofscreen"
width = 8

[engine]
alpha = 20.0
osc_port = 9000

[engien]
beta = 1.0
"""


def problems_of(text: str) -> list[str]:
    with pytest.raises(ConfigError) as info:
        cfg.parse_config(text, "box.toml")
    assert str(info.value).startswith("box.toml: ")
    return info.value.problems


def test_every_problem_is_reported_at_once_with_key_and_line():
    problems = problems_of(BAD)
    assert len(problems) == 7
    expected = [
        ("line 3:", "song.databse", "did you mean 'song.database'"),
        ("line 4:", "song.loop", "boolean"),
        ("line 7:", "display.backend", "did you mean 'offscreen'"),
        ("line 8:", "display.width", "below the minimum 16"),
        ("line 11:", "engine.alpha", "outside [0.0, 10.0]"),
        ("line 12:", "engine.osc_port", "did you mean 'outputs.osc_port'"),
        ("line 14:", "engien", "did you mean [engine]"),
    ]
    for problem, (line, key, why) in zip(problems, expected):
        assert problem.startswith(f"{line} {key}: "), problem
        assert why in problem, problem


def test_a_good_file_gives_typed_values_and_defaults_for_the_rest():
    config = cfg.parse_config('[song]\ndatabase = "~/a.dbx"\nloop = false\n[sensor]\nurl = "none"\n'
                              '[engine]\nalpha = 2\nswitch_at = "beat"\n[display]\nfps = 25\n')
    assert config["song.database"].endswith("/a.dbx") and not config["song.database"].startswith("~")
    assert config["song.loop"] is False
    assert config["sensor.url"] == ["none"]  # one URL is a list of one
    assert config["display.fps"] == 25.0 and isinstance(config["display.fps"], float)
    assert config["display.width"] == 1280  # default
    settings = config.engine_settings()
    assert settings.alpha == 2 and settings.switch_at == "beat"
    assert config.given == {"song.database", "song.loop", "sensor.url", "engine.alpha",
                            "engine.switch_at", "display.fps"}


@pytest.mark.parametrize("text, why", [
    ("[display]\nwidth = 1280.5\n", "expected an integer"),
    ("[display]\nwidth = true\n", "expected an integer"),
    ("[display]\nheight = 9000\n", "above the maximum 8192"),
    ("[audio]\nlatency = 0.0\n", "below the minimum 0.005"),
    ("[audio]\nvolume = nan\n", "finite"),
    ("[outputs]\nosc_port = 70000\n", "above the maximum 65535"),
    ("[sensor]\nurl = [\"hid://057e:0306\", 3]\n", "entry 2"),
    ("[sensor]\nurl = \"\"\n", "must not be empty"),
    ("[engine]\nd_min = 1.5\n", "outside [0.0, 1.0]"),
    ("[engine]\nplain_share = 1.5\n", "outside [0.0, 1.0]"),
    ("[engine]\nplain_share = \"all\"\n", "expected a number in [0.0, 1.0]"),
    ("[engine]\ngravity = \"on\"\n", "not one of track, magnitude, keep"),
])
def test_types_and_ranges(text, why):
    (problem,) = problems_of(text)
    assert why in problem and problem.startswith("line 2: ")


def test_keys_that_clash_are_checked_together_and_point_at_a_line():
    # Each is in range on its own; together low >= high.
    (problem,) = problems_of("[engine]\nrange_high_pct = 50.0\nrange_low_pct = 60.0\n")
    assert "must be below range_high_pct" in problem and problem.startswith("line 3: engine.range_low_pct")
    # Both moved together is fine.
    config = cfg.parse_config("[engine]\nrange_low_pct = 95.0\nrange_high_pct = 99.0\n")
    assert config.engine_settings().range_low_pct == 95.0


def test_toml_syntax_error_names_the_line():
    with pytest.raises(ConfigError, match=r"box.toml: not valid TOML: .*line 3"):
        cfg.parse_config("[song]\nloop = true\nloop = = 3\n", "box.toml")


def test_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        cfg.load_config(tmp_path / "nope.toml")
    assert cfg.load_config(tmp_path / "nope.toml", missing_ok=True).values == cfg.defaults().values


def test_runtime_set_goes_through_the_same_schema():
    base = cfg.defaults()
    changed = base.with_values({"engine.alpha": cfg.parse_setting("engine.alpha", "0.5"),
                                "sensor.url": cfg.parse_setting("sensor.url", "serial:///dev/ttyUSB0?baud=115200"),
                                "song.loop": cfg.parse_setting("song.loop", "false")})
    assert changed["engine.alpha"] == 0.5 and changed["sensor.url"] == ["serial:///dev/ttyUSB0?baud=115200"]
    assert changed["song.loop"] is False and base["song.loop"] is True  # the original is untouched
    assert changed.changed_sections(base) == {"engine", "sensor", "song"}
    with pytest.raises(ConfigError) as info:
        base.with_values({"engine.alpah": 1.0, "display.fps": 1000, "nosuch": 1})
    text = str(info.value)
    assert "3 problems" in text
    assert "did you mean 'engine.alpha'" in text and "above the maximum 240" in text


def test_locate_keys_handles_dotted_and_quoted_keys():
    lines = cfg.locate_keys('a = 1\n[song]\n"loop" = true\n\n[ outputs ]\nosc_host = "x" # c\n')
    assert lines["song"] == 2 and lines["song.loop"] == 3 and lines["outputs.osc_host"] == 6


def test_the_shipped_config_is_accepted():
    shipped = REPO / "deploy" / "config.toml"
    if not shipped.exists():
        pytest.skip("deploy/config.toml is not written yet")
    config = cfg.load_config(shipped)
    assert config["audio.backend"] in ("alsa", "null")


def test_every_schema_default_passes_its_own_check():
    for section, options in cfg.SCHEMA.items():
        for name, option in options.items():
            assert option.value.parse(option.default) == option.default, f"{section}.{name}"


# ---------------------------------------------------------------------------------- reloads
def test_a_bad_reload_keeps_the_running_config_and_says_why(tmp_path):
    from appliance.audio import VirtualClock
    from appliance.daemon import Daemon

    from engine_fixtures import synthetic_database

    db = synthetic_database(tmp_path / "song.dbx")
    path = tmp_path / "config.toml"
    path.write_text(f'[song]\ndatabase = "{db}"\n[audio]\nbackend = "null"\n[display]\nbackend = "none"\n'
                    '[sensor]\nurl = "none"\n[control]\nsocket = ""\n[engine]\nalpha = 2.0\n')
    daemon = Daemon(str(path), clock=VirtualClock())
    daemon.start()
    try:
        daemon.step()
        assert daemon.halted is None and daemon.config["engine.alpha"] == 2.0
        path.write_text(path.read_text().replace("alpha = 2.0", "alpha = 3.0\nbeta = -1.0\nalhpa = 1"))
        reply = daemon.reload()
        assert reply["ok"] is False and "keeping the running config" in reply["error"]
        assert "line 13: engine.beta" in reply["error"] and "did you mean 'engine.alpha'" in reply["error"]
        assert daemon.config["engine.alpha"] == 2.0 and daemon.halted is None
        assert daemon.session.engine.settings.alpha == 2.0
        assert any("reload refused" in note for note in daemon.notes)
        daemon.step()  # still dancing
        path.write_text(path.read_text().replace("\nbeta = -1.0\nalhpa = 1", ""))
        assert daemon.reload() == {"ok": True}
        assert daemon.config["engine.alpha"] == 3.0 and daemon.session.engine.settings.alpha == 3.0
    finally:
        daemon.close()
