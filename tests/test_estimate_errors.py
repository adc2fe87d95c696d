"""`vcmd estimate` refuses unusable recordings with one line that says why."""

from __future__ import annotations

import pytest

from .conftest import CONFIG, run_cli, run_cli_here

GOOD = "t,v,i\n0,0,0\n0.0001,0.01,0.001\n0.0002,0.02,0.002\n"


@pytest.mark.parametrize("text,words", [
    ("", "empty"),
    ("t,v\n0,0\n0.0001,0\n", "no column 'i'"),
    ("t,v,i\n0,0,0\n0,0,0\n", "time does not increase"),
    ("t,v,i\n0,0,0\n0.0001,nan,0\n0.0002,0,0\n", "non-number"),
    ("t,v,i\n0,0,0\n0.0001,0,0\n0.0005,0,0\n0.0006,0,0\n", "gap in time"),
    ("t,v,i\n", "no data rows"),
    ("t,v_mV,i\n0,0,0\n0.0001,0,0\n", "not in SI units"),
    ("t,v,i\n0,0\n0.0001,0,0\n", "not 3 numbers"),
])
def test_bad_recordings(tmp_path, text, words):
    rec = tmp_path / "rec.csv"
    rec.write_text(text)
    proc = run_cli_here("estimate", str(CONFIG / "sim-dpf.yaml"), str(rec), "-o", str(tmp_path / "o.csv"))
    assert proc.returncode == 1
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and words in lines[0], proc.stderr


def test_plain_t_v_i_recording_works(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text(GOOD)
    out = tmp_path / "o.csv"
    proc = run_cli_here("estimate", str(CONFIG / "sim-dpf.yaml"), str(rec), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    lines = out.read_text().splitlines()
    assert lines[0] == "t_s,x_m" and len(lines) == 4
    assert proc.stdout == f"wrote {out} (3 rows)\n"      # success says so, in one line


def test_partial_last_line_is_dropped(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text(GOOD + "0.0003,0.0")         # cut by a crash mid-line
    out = tmp_path / "o.csv"
    proc = run_cli_here("estimate", str(CONFIG / "sim-dpf.yaml"), str(rec), "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    assert "partial line" in proc.stderr
    assert len(out.read_text().splitlines()) == 4


def test_multi_axis_needs_axis(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text("t_s,x.v_V,x.i_A,y.v_V,y.i_A\n0,0,0,0,0\n0.0001,0,0,0,0\n")
    proc = run_cli_here("estimate", str(CONFIG / "sim-xy.yaml"), str(rec), "-o", str(tmp_path / "o.csv"))
    assert proc.returncode == 1 and "choose one with --axis" in proc.stderr


def test_unwritable_output_is_one_line(tmp_path):
    rec = tmp_path / "rec.csv"
    rec.write_text(GOOD)
    for cmd in (("estimate", str(CONFIG / "sim-dpf.yaml"), str(rec), "-o", "/dev/full"),
                ("run", str(CONFIG / "sim-dpf.yaml"), "--duration", "0.2", "--record", "/dev/full")):
        proc = run_cli(*cmd)
        assert "Traceback" not in proc.stderr, (cmd, proc.stderr)
        assert proc.returncode != 0 or "RECORDING FAILED" in proc.stdout, (cmd, proc.stdout, proc.stderr)


@pytest.mark.parametrize("big", ["1e308", "1e200"])
def test_readings_that_overflow_the_model_are_refused_not_written(tmp_path, big):
    """Every value is finite, so the recording passes its own checks; the estimate is not, and a
    file of nan and -inf rows would pass for a result (issue 12)."""
    rows = "".join(f"{n * 1e-4:.4f},{'-' if n % 2 else ''}{big},{'' if n % 3 else '-'}{big}\n" for n in range(200))
    rec = tmp_path / "rec.csv"
    rec.write_text("t,v,i\n" + rows)
    out = tmp_path / "o.csv"
    proc = run_cli_here("estimate", str(CONFIG / "sim-dpf.yaml"), str(rec), "-o", str(out))
    assert proc.returncode == 1
    assert proc.stderr.count("\n") == 1 and "Warning" not in proc.stderr, proc.stderr    # no numpy warnings
    assert "the estimate of axis x is not a finite number from data row" in proc.stderr
    assert "nothing written" in proc.stderr and not out.exists()
