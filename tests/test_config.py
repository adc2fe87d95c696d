"""Config loading: every malformed file gets one line naming file, line and key path."""

from __future__ import annotations

import pytest

from vcmd import config, schema
from vcmd.errors import ConfigError

from .conftest import CONFIG, SMALL_XY, run_cli, run_cli_here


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
    ("position_m: [-0.006, 0.006], following", "position_m: [-1.0e308, 1.0e308], following",
     "axes.x.limits.position_m", "switches the soft limits off in effect"),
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
    ("{kind: kalman}          #", "{kind: kalman, track_force: maybe}          #", "axes.x.estimator.track_force",
     "must be true, false or null"),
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
    proc = run_cli_here("check", str(file))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "axes.x.coil.resistance_ohm" in lines[0]


def test_check_cli_prints_resolved_config():
    proc = run_cli_here("check", str(CONFIG / "sim-xy.yaml"))
    assert proc.returncode == 0, proc.stderr
    assert "OK" in proc.stdout
    assert "track_resistance" in proc.stdout      # defaults are filled in


@pytest.mark.parametrize("name, counts", [("sim-dpf.yaml", "1 axis, 1 device,"), ("sim-xy.yaml", "2 axes, 1 device,")])
def test_check_counts_in_words_that_agree(name, counts):
    proc = run_cli_here("check", str(CONFIG / name))
    assert proc.returncode == 0, proc.stderr
    assert f"OK ({counts} " in proc.stdout.splitlines()[0], proc.stdout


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
    proc = run_cli_here("check", "no/such/file.yaml")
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


# -- bounded loading (issue 12): the C loader, size, depth, special files, numbers, socket mode ---

LOADERS = sorted(schema.LOADERS)


@pytest.fixture(params=LOADERS)
def loader(request, monkeypatch):
    """Run a test through each YAML loader vcmd may use: libyaml's where installed, and the
    pure-Python one it falls back to. Both must give the same errors on the same lines."""
    monkeypatch.setattr(schema, "DEFAULT_LOADER", request.param)
    return request.param


def test_the_c_loader_is_used_where_installed():
    import yaml

    if getattr(yaml, "__with_libyaml__", False):
        assert schema.DEFAULT_LOADER == "c"
        assert issubclass(schema.LOADERS["c"], yaml.CSafeLoader)
    assert issubclass(schema.LOADERS["python"], yaml.SafeLoader)
    # the exponent-float resolver is vcmd's own: PyYAML's loaders are left as they were
    assert yaml.safe_load("a: 1e9") == {"a": "1e9"}


@pytest.mark.parametrize("old,new,path,words", MALFORMED, ids=[m[2] for m in MALFORMED])
def test_both_loaders_give_the_same_line(write_config, monkeypatch, old, new, path, words):
    file = write_config(SMALL_XY.replace(old, new, 1))
    messages = set()
    for name in LOADERS:
        monkeypatch.setattr(schema, "DEFAULT_LOADER", name)
        with pytest.raises(ConfigError) as err:
            config.load(file)
        assert path in str(err.value) and words in str(err.value), name
        messages.add(str(err.value))
    assert len(messages) == 1, messages


@pytest.mark.parametrize("text,line,words", [
    ("a: &x [*x]\n", 1, "aliases"),
    ("loop: {rate_hz: 1000}\nloop: {rate_hz: 2000}\n", 2, "given twice"),
    ("loop:\n  rate_hz: 1000\n  settle_s: 0.1\n  rate_hz: 2000\n", 4, "loop.rate_hz: key given twice"),
    ("axes: [1, 2\n", None, "not valid YAML"),
])
def test_aliases_duplicates_and_syntax_with_each_loader(write_config, loader, text, line, words):
    file = write_config(text)
    with pytest.raises(ConfigError) as err:
        config.load(file)
    message = str(err.value)
    assert words in message and "\n" not in message
    if line is not None:
        assert message.startswith(f"{file}:{line}: ")


def _nested(depth: int, flow: bool) -> str:
    if flow:
        return "a: " + "[" * depth + "]" * depth + "\n"
    return "".join("  " * i + "a:\n" for i in range(depth)) + "  " * depth + "a: 1\n"


@pytest.mark.parametrize("flow", [False, True], ids=["block", "flow"])
def test_deep_nesting_is_one_line(write_config, loader, flow):
    with pytest.raises(ConfigError) as err:
        config.load(write_config(_nested(500, flow)))
    assert f"nested more than {schema.MAX_CONFIG_DEPTH} levels deep" in str(err.value)
    # the limit is the limit: at it the text parses (and is then refused for what it says)
    with pytest.raises(ConfigError) as err:
        config.load(write_config(_nested(schema.MAX_CONFIG_DEPTH - 1, flow)))
    assert "unknown key" in str(err.value)


def test_deep_nesting_on_the_command_line_is_one_line(write_config):
    proc = run_cli("check", str(write_config(_nested(500, False))), timeout=60)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1 and "levels deep" in proc.stderr


def test_a_file_over_the_size_limit_is_refused_unread(write_config):
    # a comment, so that only the size can be the problem
    text = SMALL_XY + "#" * (schema.MAX_CONFIG_BYTES - len(SMALL_XY.encode()) + 1) + "\n"
    with pytest.raises(ConfigError) as err:
        config.load(write_config(text))
    assert "larger than 1 MiB" in str(err.value) and "\n" not in str(err.value)
    with pytest.raises(ConfigError) as err:
        config.loads(text, file="big.yaml")
    assert "larger than 1 MiB" in str(err.value)
    fits = SMALL_XY + "#" * (schema.MAX_CONFIG_BYTES - len(SMALL_XY.encode()) - 1) + "\n"
    assert len(fits.encode()) == schema.MAX_CONFIG_BYTES
    assert config.load(write_config(fits)).axes


def test_dev_zero_is_refused_in_one_line():
    proc = run_cli("check", "/dev/zero", timeout=60)
    assert proc.returncode == 1 and "Traceback" not in proc.stderr
    assert proc.stderr.strip() == ("vcmd: error: /dev/zero: is a device, not a regular file: a config is a "
                                   "YAML text file")


def test_a_fifo_and_a_directory_are_refused_without_waiting(tmp_path):
    import os

    fifo = tmp_path / "cfg.fifo"
    os.mkfifo(fifo)
    # nobody writes to it: an open(2) without O_NONBLOCK would wait here for ever (timeout: fail)
    proc = run_cli("check", str(fifo), timeout=60)
    assert proc.returncode == 1 and "is a FIFO, not a regular file" in proc.stderr
    with pytest.raises(ConfigError, match="is a directory, not a regular file"):
        config.load(tmp_path)


@pytest.mark.parametrize("written,value", [("1.0e9", 1e9), ("1e9", 1e9), ("1e-3", 1e-3), ("-2.5E+2", -250.0),
                                           ("1.0e+9", 1e9), (".5e1", 5.0)])
def test_exponent_floats_are_numbers(loader, written, value):
    data, _ = schema.load_yaml(f"a: {written}\nb: '{written}'\n")
    assert data["a"] == value and isinstance(data["a"], float)
    assert data["b"] == written                      # quoted, it is the string it says it is


def test_rate_hz_1e9_is_out_of_range_not_a_string(write_config, loader):
    for written in ("1.0e9", "1e9"):
        with pytest.raises(ConfigError) as err:
            config.load(write_config(SMALL_XY.replace("rate_hz: 10000 ", f"rate_hz: {written} ", 1)))
        assert "loop.rate_hz: must be <= 100000 (got 1e+09)" in str(err.value)
    cfg = config.load(write_config(SMALL_XY.replace("rate_hz: 10000 ", "rate_hz: 2e3 ", 1)))
    assert cfg.loop.rate_hz == 2000.0


@pytest.mark.parametrize("mode", ["0777", "0666", "0662", "0002"])
def test_a_world_writable_socket_is_refused(write_config, mode):
    file = write_config(SMALL_XY + f"\ndaemon: {{socket_mode: {mode}}}\n")
    with pytest.raises(ConfigError) as err:
        config.load(file)
    message = str(err.value)
    assert message.startswith(f"{file}:{len(SMALL_XY.splitlines()) + 2}: daemon.socket_mode: {mode} lets every "
                              "local user command the stage")
    assert "unsafe_world_writable_socket: true" in message and "\n" not in message
    cfg = config.load(write_config(SMALL_XY + f"\ndaemon: {{socket_mode: {mode}, "
                                              "unsafe_world_writable_socket: true}\n"))
    assert cfg.daemon.socket_mode == int(mode, 8)


@pytest.mark.parametrize("mode", ["0660", "0600", "0664", "0640"])
def test_group_and_owner_socket_modes_load(write_config, mode):
    cfg = config.load(write_config(SMALL_XY + f"\ndaemon: {{socket_mode: {mode}}}\n"))
    assert cfg.daemon.socket_mode == int(mode, 8) and not cfg.daemon.unsafe_world_writable_socket
