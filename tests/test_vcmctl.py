"""vcmctl on its own: where its options may go, and which exit code each way a request ends gets.

Against a stand-in daemon (a Unix socket served by a thread with canned replies), so every
path, including the racy ones a real daemon gives only sometimes, is taken every time.
"""

from __future__ import annotations

import json
import os
import socket
import threading

import pytest

from vcmd.cli import vcmctl
from vcmd.protocol import VERSION

STATUS = {"version": VERSION, "ok": True, "state": "running", "config": "fake.yaml", "faults": [],
          "loop": {"rate_hz": 2000.0, "measured_rate_hz": 2000.0, "t_s": 1.0, "overruns": 0,
                   "missed_ticks": 0, "worst_lateness_s": 0.0},
          "axes": {}, "recording": None}
BUSY = {"version": VERSION, "ok": False, "error": {"code": "busy", "message": "too many clients (at most 16)"}}
REFUSED = {"version": VERSION, "ok": False, "error": {"code": "refused", "message": "axis x is not enabled"}}


class FakeDaemon:
    """Accepts one connection after another; ``answer(request) -> reply or None`` (None: close
    without a word). With ``before_request`` the reply is sent and the connection closed as soon
    as it is accepted, the way a daemon with every client slot taken does."""

    def __init__(self, path: str, answer=None, *, before_request: dict | None = None, connections: int = 1):
        self.path = path
        self.answer = answer or (lambda req: {**STATUS, "id": req.get("id")})
        self.before_request = before_request
        self.requests: list[dict] = []
        self.listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        self.listener.bind(path)
        self.listener.listen(4)
        self.thread = threading.Thread(target=self._serve, args=(connections,), daemon=True)
        self.thread.start()

    def _serve(self, connections: int) -> None:
        for _ in range(connections):
            conn, _ = self.listener.accept()
            with conn:
                if self.before_request is not None:
                    conn.sendall((json.dumps(self.before_request) + "\n").encode())
                    continue
                line = conn.makefile("rb").readline()
                if not line:
                    continue
                req = json.loads(line)
                self.requests.append(req)
                reply = self.answer(req)
                if reply is not None:
                    conn.sendall((json.dumps(reply) + "\n").encode())

    def close(self) -> None:
        self.thread.join(5)
        self.listener.close()


@pytest.fixture
def sock(tmp_path):
    return str(tmp_path / "vcmd.sock")


def _parse(*argv: str):
    return vcmctl._parser().parse_args(list(argv))


# -- where the options go ------------------------------------------------------------------------

@pytest.mark.parametrize("argv", [
    ["--json", "status"], ["status", "--json"], ["--json", "status", "--json"],
])
def test_json_before_or_after_the_command(argv):
    assert _parse(*argv).json is True
    assert _parse("status").json is False


@pytest.mark.parametrize("argv,socket_path,timeout", [
    (["--socket", "/a", "--timeout", "3", "status"], "/a", 3.0),
    (["status", "--socket", "/a", "--timeout", "3"], "/a", 3.0),
    (["--socket", "/a", "status", "--timeout", "3"], "/a", 3.0),
    # given twice: the last on the line counts, as for any repeated argparse option
    (["--socket", "/a", "--timeout", "3", "status", "--socket", "/b", "--timeout", "4"], "/b", 4.0),
    (["--socket", "/a", "--socket", "/b", "status"], "/b", 10.0),
    (["status", "--socket", "/a", "--socket", "/b"], "/b", 10.0),
])
def test_socket_and_timeout_before_or_after_the_command(argv, socket_path, timeout):
    args = _parse(*argv)
    assert (args.socket, args.timeout) == (socket_path, timeout)


def test_the_defaults_come_from_the_top_level_only(monkeypatch):
    monkeypatch.setenv("VCMD_SOCKET", "/env.sock")
    args = _parse("status")
    assert (args.socket, args.json, args.timeout) == ("/env.sock", False, 10.0)
    # a command's parser sets nothing it was not given: the value before the command stands
    args = _parse("--socket", "/a", "--json", "--timeout", "2", "status")
    assert (args.socket, args.json, args.timeout) == ("/a", True, 2.0)


@pytest.mark.parametrize("argv", [
    ["enable", "x", "--json"], ["enable", "--json", "x"], ["move", "x=1mm", "--json"],
    ["move", "--json", "x=1mm", "--velocity", "5mm/s"], ["record", "start", "r.csv", "--json"],
    ["scan", "circle:diameter=2mm,frequency=0.15Hz", "--duration", "0", "--json"],
    ["watch", "--count", "3", "--json"], ["gains", "--kp", "9000", "--json"], ["stall", "0.1", "--json"],
    ["limits", "--current", "1A", "--json"], ["identify", "x", "electrical", "--json"], ["clear", "--json"],
])
def test_every_command_takes_the_common_options_after_it(argv):
    args = _parse(*argv, "--socket", "/s")
    assert args.json is True and args.socket == "/s" and args.command == argv[0]


def test_a_timeout_takes_a_unit():
    assert _parse("--timeout", "500ms", "status").timeout == 0.5
    assert _parse("status", "--timeout", "2s").timeout == 2.0


@pytest.mark.parametrize("value", ["0", "-1", "nan", "inf", "soon", "5x", "2Hz"])
def test_a_timeout_that_is_no_positive_number_is_a_usage_error(value, capsys):
    for argv in (["--timeout", value, "status"], ["status", "--timeout", value]):
        with pytest.raises(SystemExit) as err:
            _parse(*argv)
        assert err.value.code == vcmctl.EXIT_USAGE
        assert "--timeout" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [("status", "--json"), ("--json", "status")])
def test_json_output_is_the_same_either_way(sock, capsys, argv):
    fake = FakeDaemon(sock)
    try:
        assert vcmctl.main([*argv, "--socket", sock]) == vcmctl.EXIT_OK
    finally:
        fake.close()
    out = capsys.readouterr().out
    assert json.loads(out)["state"] == "running"


# -- exit codes ----------------------------------------------------------------------------------

def test_busy_reply_is_exit_6(sock, capsys):
    fake = FakeDaemon(sock, lambda req: {**BUSY, "id": req["id"]})
    try:
        assert vcmctl.main(["--socket", sock, "enable"]) == vcmctl.EXIT_BUSY == 6
    finally:
        fake.close()
    assert capsys.readouterr().err == "vcmctl: busy: too many clients (at most 16)\n"


def test_busy_before_the_request_was_written_is_exit_6_too(sock, capsys):
    """The daemon with every slot taken answers busy and closes at accept. When that close
    comes before vcmctl writes its request, the write fails (EPIPE); the busy reply is still
    in the socket's buffer, and it is the answer: exit 6, not 'connection broke' (exit 5)."""
    fake = FakeDaemon(sock, before_request=BUSY)
    client = vcmctl.Client(sock, timeout=5)
    fake.close()                                   # accepted, answered and closed: before our send
    try:
        with pytest.raises(BrokenPipeError):       # what a bare write meets now
            client.sock.sendall(b"\n")
        reply = client.request("status")
    finally:
        client.close()
    assert reply == BUSY
    # and through main, whichever of send and close comes first
    fake = FakeDaemon(sock + "2", before_request=BUSY)
    try:
        assert vcmctl.main(["--socket", sock + "2", "status"]) == vcmctl.EXIT_BUSY
    finally:
        fake.close()
    assert "busy: too many clients" in capsys.readouterr().err


def test_busy_with_json_is_exit_6_and_prints_the_reply(sock, capsys):
    fake = FakeDaemon(sock, lambda req: {**BUSY, "id": req["id"]})
    try:
        assert vcmctl.main(["status", "--json", "--socket", sock]) == vcmctl.EXIT_BUSY
    finally:
        fake.close()
    assert json.loads(capsys.readouterr().out)["error"]["code"] == "busy"


def test_a_full_connection_queue_is_busy(sock, capsys):
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(sock)
    listener.listen(0)                                 # never accepts: the queue fills
    queued = []
    try:
        while True:                                    # fill it, however long the kernel makes it
            c = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            c.setblocking(False)
            queued.append(c)
            try:
                c.connect(sock)
            except BlockingIOError:
                break
            assert len(queued) < 100
        assert vcmctl.main(["--socket", sock, "status"]) == vcmctl.EXIT_BUSY
    finally:
        for c in queued:
            c.close()
        listener.close()
    err = capsys.readouterr().err
    assert err.startswith("vcmctl: busy: ") and err.count("\n") == 1


def test_refused_is_exit_1(sock, capsys):
    fake = FakeDaemon(sock, lambda req: {**REFUSED, "id": req["id"]})
    try:
        assert vcmctl.main(["--socket", sock, "move", "x=1mm"]) == vcmctl.EXIT_REFUSED == 1
    finally:
        fake.close()
    assert fake.requests[0]["positions_m"] == {"x": 0.001}
    assert capsys.readouterr().err == "vcmctl: refused: axis x is not enabled\n"


def test_a_fault_on_status_is_exit_3(sock):
    fault = {"axis": "x", "cause": "following error", "t_s": 1.0, "detail": ""}
    fake = FakeDaemon(sock, lambda req: {**STATUS, "faults": [fault]})
    try:
        assert vcmctl.main(["--socket", sock, "status"]) == vcmctl.EXIT_FAULT == 3
    finally:
        fake.close()


def test_no_daemon_is_exit_4(sock, capsys):
    assert vcmctl.main(["--socket", sock, "status"]) == vcmctl.EXIT_NO_DAEMON == 4
    assert "no daemon socket" in capsys.readouterr().err
    stale = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stale.bind(sock)                                   # a socket file nobody listens on
    try:
        assert vcmctl.main(["--socket", sock, "status"]) == vcmctl.EXIT_NO_DAEMON
    finally:
        stale.close()
    assert "nothing listens on" in capsys.readouterr().err


def test_closed_without_a_reply_or_no_reply_in_time_is_exit_5(sock, capsys):
    fake = FakeDaemon(sock, lambda req: None)
    try:
        assert vcmctl.main(["--socket", sock, "status"]) == vcmctl.EXIT_BROKEN == 5
    finally:
        fake.close()
    assert "closed the connection" in capsys.readouterr().err
    silent = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    silent.bind(sock + "2")
    silent.listen(1)                                   # connects, never answers
    try:
        assert vcmctl.main(["status", "--socket", sock + "2", "--timeout", "0.2"]) == vcmctl.EXIT_BROKEN
    finally:
        silent.close()
    assert "did not answer in time" in capsys.readouterr().err


@pytest.mark.parametrize("argv", [["gains", "--kp", "nan"], ["gains", "--ki", "1e999"], ["move", "x"],
                                  ["move", "x=1e999mm"], ["move", "x=1mm", "x=2mm"], ["watch", "--count", "0"],
                                  ["watch", "--decimation", "-3"], ["frobnicate"]])
def test_values_vcmctl_cannot_send_are_usage_errors(sock, argv, capsys):
    try:
        code = vcmctl.main(["--socket", sock, *argv])
    except SystemExit as err:                          # argparse's own
        code = err.code
    assert code == vcmctl.EXIT_USAGE
    err = capsys.readouterr().err
    assert "Traceback" not in err and err.strip()
    assert not os.path.exists(sock)


def test_every_exit_code_is_documented():
    codes = {name: value for name, value in vars(vcmctl).items() if name.startswith("EXIT_") and
             isinstance(value, int)}
    assert sorted(codes.values()) == [0, 1, 2, 3, 4, 5, 6, 130]
    for value in codes.values():
        assert f"{value} " in vcmctl.EXIT_CODES_HELP
        assert f"    {value} " in vcmctl.__doc__
    parser = vcmctl._parser()
    status = next(a for a in parser._actions if a.dest == "command").choices["status"]
    for text in (parser.format_help(), status.format_help()):
        assert " ".join(vcmctl.EXIT_CODES_HELP.split()) in " ".join(text.split())


# -- human output of values no stage reaches -----------------------------------------------------

def test_human_output_never_prints_inf_mm():
    assert vcmctl.format_reply("move", {"moves": {"x": {"from_m": 0.0, "to_m": 0.001, "duration_s": 0.2}}}) \
        == "x: 0.0000 mm -> 1.0000 mm in 0.200 s"
    wide = {"limits": {"x": {"current_a": 2.0, "position_m": [-1e308, 1e308], "following_error_m": 0.0005}}}
    assert vcmctl.format_reply("limits", wide) == \
        "x: current 2 A, position [-1e+308, 1e+308] m, following error 500 um"
    axis = {"enabled": True, "activity": "hold", "estimate_m": 1e308, "reference_m": None,
            "true_position_m": -3.0, "tracking_error_m": 1e300, "current_a": None, "resistance_ohm": None}
    table = vcmctl.format_status({**STATUS, "axes": {"x": axis}})
    row = table.splitlines()[-1]
    assert "inf" not in row and ">1 m" in row and "<-1 m" in row and len(row) < 80


def test_a_watch_the_daemon_ends_with_busy_is_exit_6(sock, capsys):
    rows = iter([{"version": VERSION, "watch": {"t_s": 1.0, "axes": {"x": [0.0, 0.0, 0.0, None, True]}}}, BUSY])

    class Streaming(FakeDaemon):
        def _serve(self, connections):
            conn, _ = self.listener.accept()
            with conn:
                req = json.loads(conn.makefile("rb").readline())
                conn.sendall((json.dumps({"version": VERSION, "id": req["id"], "ok": True, "watching": True,
                                          "axes": ["x"]}) + "\n").encode())
                for msg in rows:
                    conn.sendall((json.dumps(msg) + "\n").encode())

    fake = Streaming(sock)
    try:
        assert vcmctl.main(["watch", "--socket", sock]) == vcmctl.EXIT_BUSY
    finally:
        fake.close()
    out, err = capsys.readouterr()
    assert "x ON " in out and err == "vcmctl: busy: too many clients (at most 16)\n"
