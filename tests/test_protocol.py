"""The control socket's request decoding (vcmd.protocol): what is refused before any command runs."""

from __future__ import annotations

import pytest

from vcmd import protocol
from vcmd.protocol import RequestError


def _refused(line: bytes) -> RequestError:
    with pytest.raises(RequestError) as err:
        protocol.decode(line)
    assert "\n" not in err.value.message
    return err.value


@pytest.mark.parametrize("line,key", [
    (b'{"version": 1, "cmd": "status", "cmd": "enable"}', "'cmd'"),           # issue 12 case 8
    (b'{"version": 1, "cmd": "enable", "cmd": "status"}', "'cmd'"),
    (b'{"version": 1, "version": 1, "cmd": "status"}', "'version'"),
    (b'{"version": 1, "id": 1, "id": 2, "cmd": "status"}', "'id'"),
    (b'{"version": 1, "cmd": "enable", "axes": ["x"], "axes": ["y"]}', "'axes'"),
    (b'{"version": 1, "cmd": "move", "positions_m": {"x": 0.0, "x": 0.004}}', "'x'"),       # nested
    (b'{"version": 1, "cmd": "scan", "spec": "hold", "x": [{"a": 1, "a": 2}]}', "'a'"),   # in a list
])
def test_a_key_given_twice_is_refused_at_any_depth(line, key):
    err = _refused(line)
    assert err.code == "bad_request"
    assert err.message == f"key {key} given twice (refused: which one would count is not obvious)"


def test_the_same_key_in_two_objects_is_not_a_duplicate():
    req = protocol.decode(b'{"version": 1, "cmd": "limits", "position_m": [-0.001, 0.001], '
                          b'"axes": ["x"], "current_a": 1.0}')
    assert req["axes"] == ["x"]
    req = protocol.decode(b'{"version": 1, "cmd": "move", "positions_m": {"x": 0.001, "y": 0.002}}')
    assert req["positions_m"] == {"x": 0.001, "y": 0.002}


@pytest.mark.parametrize("line,code,words", [
    (b'{"version": 1, "cmd": "status", "x": NaN}', "bad_request", "not a number JSON allows"),
    (b'[1, 2]', "bad_request", "a JSON object"),
    (b'{"version": 2, "cmd": "status"}', "bad_request", "'version' must be 1"),
    (b'{"version": 1, "cmd": "frob"}', "bad_request", "unknown cmd"),
    (b'\xff\xfe', "bad_request", "not UTF-8"),
    (b'{"version": 1, "cmd": "status", "axes": []}', "bad_request", "unknown key 'axes'"),
])
def test_other_malformed_requests_stay_refused(line, code, words):
    err = _refused(line)
    assert err.code == code and words in err.message
