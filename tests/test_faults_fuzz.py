"""Property-based: whatever text comes in, the config loader and the scan-spec parser answer
with a valid object or their one-line error (ConfigError / SpecError), never another exception.

A config is what an operator edits by hand and a scan spec is typed on a command line: a
traceback there is a bug, and a crash in the loader must never be the way a bad file is
refused.
"""

from __future__ import annotations

import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vcmd import config
from vcmd.errors import ConfigError, SpecError
from vcmd.trajectory import PATTERNS, Scan, parse_scan

from .conftest import SMALL_XY

BASE = yaml.safe_load(SMALL_XY)
FUZZ = settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
#: a whole config through the pure-Python YAML parser costs ~80 ms: fewer, deeper examples
FUZZ_CONFIG = settings(FUZZ, max_examples=100)

#: words the schema knows, so random structures reach deep into it
KEYS = ["loop", "rate_hz", "settle_s", "devices", "plant", "driver", "sim", "stage", "biflex-xy", "dpf", "seed",
        "amplifier", "adc", "bits", "faults", "kind", "channel", "at_s", "open_coil", "axes", "x", "y", "coil",
        "resistance_ohm", "inductance_h", "force_constant_n_per_a", "stiffness_n_per_m", "mass_kg",
        "damping_n_s_per_m", "sense", "drive", "device", "estimator", "kalman", "backemf", "pid", "kp",
        "limits", "current_a", "position_m", "following_error_m", "protection", "model_check_sigma",
        "unsafe_disable_i2t", "rated_current_a", "telemetry", "ring_s", "scan", "daemon", "socket_mode",
        "channels", "realtime", "priority", "clock", "auto", "virtual", "vcmd.hal.sim:SimDriver", "os:system"]

scalars = st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                    st.floats(allow_nan=True, allow_infinity=True), st.sampled_from(KEYS),
                    st.text(max_size=12))
keys = st.one_of(st.sampled_from(KEYS), st.text(max_size=8), st.integers(-3, 3), st.booleans(), st.none())
structures = st.recursive(scalars, lambda inner: st.one_of(st.lists(inner, max_size=4),
                                                           st.dictionaries(keys, inner, max_size=5)),
                          max_leaves=30)


def _answer(text: str) -> None:
    try:
        result = config.loads(text, file="fuzz.yaml")
    except ConfigError as err:
        message = str(err)
        assert message and "\n" not in message, message
    else:
        assert isinstance(result, config.Config)


def _paths(node, prefix=()):
    """Every key path in a parsed config."""
    if isinstance(node, dict):
        for key, value in node.items():
            yield prefix + (key,)
            yield from _paths(value, prefix + (key,))
    elif isinstance(node, list):
        for index, value in enumerate(node):
            yield prefix + (index,)
            yield from _paths(value, prefix + (index,))


PATHS = list(_paths(BASE))


def _replace(node, path, value):
    if len(path) == 1:
        node[path[0]] = value
        return
    _replace(node[path[0]], path[1:], value)


@FUZZ_CONFIG
@given(structures)
def test_random_structures_load_or_give_one_line_error(data):
    _answer(yaml.safe_dump(data, allow_unicode=True))


@FUZZ_CONFIG
@given(st.lists(st.tuples(st.sampled_from(PATHS), structures), min_size=1, max_size=3))
def test_the_default_config_with_random_values_loads_or_gives_one_line_error(edits):
    """Mutate the real config at real key paths: this is where a loader bug would hide."""
    import copy

    data = copy.deepcopy(BASE)
    for path, value in edits:
        try:
            _replace(data, path, value)
        except (KeyError, IndexError, TypeError):
            pass                                  # an earlier edit removed that path
    _answer(yaml.safe_dump(data, allow_unicode=True))


@FUZZ
@given(st.text(alphabet=st.sampled_from(list("{}[]:,-?&*!|>'\"#% \n\tab01.e") + ["\u00e9"]), max_size=80))
def test_random_yaml_text_loads_or_gives_one_line_error(text):
    _answer(text)


spec_words = st.sampled_from(list(PATTERNS) + ["axis", "axes", "amplitude", "frequency", "diameter", "fx", "fy",
                                         "ramp", "position", "direction", "width", "height", "lines", "phase",
                                         "x", "y", "x/y", "y/x", "cw", "ccw", "1mm", "2.5mm", "1Hz", "0.15Hz",
                                         "90deg", "-1Hz", "1e3um", "nan", "inf", "0", "1parsec", "0.3s"])
spec_seps = st.sampled_from([":", ",", "=", "", " ", "/", ":="])


@FUZZ
@given(st.lists(st.tuples(spec_words, spec_seps), max_size=10))
def test_scan_specs_from_spec_words_parse_or_give_spec_error(parts):
    _answer_spec("".join(w + s for w, s in parts))


@FUZZ
@given(st.text(max_size=60))
def test_random_scan_strings_parse_or_give_spec_error(text):
    _answer_spec(text)


def _answer_spec(spec: str) -> None:
    try:
        scan = parse_scan(spec, ["x", "y"])
    except SpecError as err:
        assert str(err) and "\n" not in str(err), str(err)
    else:
        assert isinstance(scan, Scan)
