"""Config loading: every malformed file gets one line naming file, line and key path."""

from __future__ import annotations

import pytest

from vcmd import config
from vcmd.errors import ConfigError

from .conftest import CONFIG, SMALL_XY, run_cli


def test_shipped_configs_load():
    for name in ("sim-xy.yaml", "sim-dpf.yaml"):
        cfg = config.load(CONFIG / name)
        assert cfg.axes and cfg.devices
    xy = config.load(CONFIG / "sim-xy.yaml")
    assert xy.axes["x"].coil.resistance_ohm == 9.1
    assert xy.axes["x"].stage.stiffness_n_per_m == 3688.0
    assert xy.virtual_time()


# (what to change in sim-xy.yaml, the key path the error must name, a word it must say)
MALFORMED = [
    ("resistance_ohm: 9.1", "resistanse_ohm: 9.1", "axes.x.coil.resistanse_ohm", "did you mean 'resistance_ohm'"),
    ("resistance_ohm: 9.1", "resistance_ohm: -9.1", "axes.x.coil.resistance_ohm", "must be > 0"),
    ("mass_kg: 6.335}", "mass_kg: heavy}", "axes.x.stage.mass_kg", "must be a number"),
    ("rate_hz: 10000 ", "rate_hz: 0 ", "loop.rate_hz", ">= 1"),
    ("driver: sim", "driver: simm", "devices.plant.driver", "unknown driver"),
    ("{kind: kalman}          #", "{kind: kalmann}          #", "axes.x.estimator.kind", "did you mean 'kalman'"),
    ("position_m: [-0.006, 0.006], following", "position_m: [0.006, -0.006], following",
     "axes.x.limits.position_m", "must be below"),
    ("following_error_m: 0.0005}", "following_error_m: 0.5}", "axes.x.limits.following_error_m",
     "can never trip"),                                # wider than the position limits: off in effect
    ("sense: {device: plant, channel: x}", "sense: {device: plant2, channel: x}", "axes.x.sense.device",
     "no device 'plant2'"),
    ("sense: {device: plant, channel: x}", "sense: {device: plant, channel: z}", "axes.x.sense.channel",
     "no channel 'z'"),
    ("bits: 16", "bits: 16.5", "devices.plant.adc.bits", "whole number"),
    ("current_a: 2.0, position_m: [-0.006, 0.006]", "position_m: [-0.006, 0.006]",
     "axes.x.limits.current_a", "missing required key"),
    ("scan: circle:diameter=2mm,frequency=0.15Hz", "scan: circle:diameter=2Hz,frequency=0.15Hz", "scan",
     "expected a length"),
    ("vibration: {force_rms_n: 0.0005", "vibration: {force_rms: 0.0005", "devices.plant.vibration.force_rms",
     "unknown key"),
    ("seed: 1 ", "seed: true ", "devices.plant.seed", "whole number"),
    ("drive: {device: plant, channel: y}", "drive: {device: plant, channel: x}", "axes.y.drive.channel",
     "already driven"),
]


@pytest.mark.parametrize("old,new,path,words", MALFORMED, ids=[m[2] for m in MALFORMED])
def test_malformed_config_names_the_key(write_config, old, new, path, words):
    assert old in SMALL_XY, old
    text = SMALL_XY.replace(old, new, 1)
    file = write_config(text)
    with pytest.raises(ConfigError) as err:
        config.load(file)
    message = str(err.value)
    assert "\n" not in message
    assert path in message
    assert words in message
    assert message.startswith(f"{file}:")
    line = int(message.split(":")[1])
    assert path.split(".")[-1] in text.splitlines()[line - 1] or path == "scan" or "missing" in message


def test_check_cli_prints_one_line_and_fails(write_config):
    file = write_config(SMALL_XY.replace("resistance_ohm: 9.1", "resistance_ohm: -1", 1))
    proc = run_cli("check", str(file))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "axes.x.coil.resistance_ohm" in lines[0]


def test_check_cli_prints_resolved_config():
    proc = run_cli("check", str(CONFIG / "sim-xy.yaml"))
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout
    assert "track_resistance" in proc.stdout      # defaults are filled in


@pytest.mark.parametrize("text,words", [
    ("", "empty"),
    ("axes: [1, 2", "not valid YAML"),
    ("devices: {}\naxes: {}\n", "at least one device"),
    ("!!python/object/apply:os.system ['true']\n", "not valid YAML"),   # safe_load only
    ("loop: {rate_hz: 1000}\nextra: 1\n", "unknown key"),
])
def test_whole_file_problems(write_config, text, words):
    with pytest.raises(ConfigError) as err:
        config.load(write_config(text))
    assert words in str(err.value)


def test_missing_file_is_one_line():
    proc = run_cli("check", "no/such/file.yaml")
    assert proc.returncode == 1
    assert proc.stderr.strip() == ("vcmd: error: no/such/file.yaml: no such file (the example configs ship "
                                   "with vcmd: `vcmd example` lists them, `vcmd example sim-xy > sim-xy.yaml` "
                                   "writes one)")


def test_configs_are_frozen():
    cfg = config.load(CONFIG / "sim-xy.yaml")
    with pytest.raises(AttributeError):
        cfg.axes["x"].coil.resistance_ohm = 1.0
    with pytest.raises(TypeError):
        cfg.axes["z"] = cfg.axes["x"]


@pytest.mark.parametrize("text,words", [
    ("a: &x [*x]\n", "aliases"),                                   # would recurse for ever
    ("loop: {rate_hz: 1000}\nloop: {rate_hz: 2000}\n", "given twice"),
])
def test_aliases_and_duplicate_keys_are_refused(write_config, text, words):
    with pytest.raises(ConfigError) as err:
        config.load(write_config(text))
    assert words in str(err.value) and "\n" not in str(err.value)
