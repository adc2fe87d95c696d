"""``vcmd plot`` and :mod:`vcmd.plot`: figures from real recordings of ``vcmd run``.

The recordings come from the real CLI on the simulator (virtual time, about a
second each) and are shared by the module. The figures are checked as
figures (which panels, which labels, which numbers in the titles) through
the library, and as files (a valid PNG of the expected size) through the CLI.
"""

from __future__ import annotations

import json
import math
import re
import struct
import subprocess
import sys
import time

import numpy as np
import pytest

from vcmd import plot, recording, telemetry
from vcmd.errors import VcmdError
from vcmd.recording import Recording

from .conftest import CONFIG, ROOT, run_cli, run_cli_here

LISSAJOUS = "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz"
TIME_PANELS = ("position", "estimate_error", "tracking_error")


def png_size(path) -> tuple[int, int]:
    """Width and height from a PNG's IHDR chunk; fails unless the file is a PNG."""
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n", "not a PNG"
    assert head[12:16] == b"IHDR"
    return struct.unpack(">II", head[16:24])


def labels(fig) -> list[str]:
    return [ax.get_label() for ax in fig.axes]


@pytest.fixture(scope="module")
def xy_run(tmp_path_factory):
    """A two-axis Lissajous recording and the run's own JSON summary."""
    path = tmp_path_factory.mktemp("rec") / "liss.csv"
    done = run_cli("run", "config/sim-xy.yaml", "--scan", LISSAJOUS, "--duration", "0.5",
                   "--record", str(path), "--json")
    assert done.returncode == 0, done.stderr
    return path, json.loads(done.stdout)


@pytest.fixture(scope="module")
def fault_run(tmp_path_factory):
    """A run that trips mid-scan: x's following-error limit (1 nm) is far inside what the
    blend-in leaves. (A scan outside the position limits is refused before it starts.)"""
    d = tmp_path_factory.mktemp("fault")
    text = (CONFIG / "sim-xy.yaml").read_text(encoding="utf-8")
    text = text.replace("following_error_m: 0.0005", "following_error_m: 0.000000001", 1)
    cfg = d / "tight.yaml"
    cfg.write_text(text, encoding="utf-8")
    path = d / "fault.csv"
    done = run_cli("run", str(cfg), "--scan", LISSAJOUS + ",ramp=50ms", "--duration", "0.5",
                   "--record", str(path), "--json")
    assert done.returncode == 3, done.stderr          # the job ran, and a fault latched
    summary = json.loads(done.stdout)
    assert summary["faults"]
    return path, summary


# -- the figure, through the library ------------------------------------------------------------

def test_two_axis_figure_has_time_panels_per_axis_and_the_xy_path(xy_run):
    rec = recording.read(xy_run[0])
    fig = plot.figure(rec)
    assert labels(fig) == [f"{a}.{p}" for a in ("x", "y") for p in TIME_PANELS] + ["xy.path", "xy.error"]
    by = {ax.get_label(): ax for ax in fig.axes}
    assert by["x.position"].get_ylabel() == "position [mm]"
    assert "[µm]" in by["x.estimate_error"].get_ylabel() and "x̂ − x" in by["x.estimate_error"].get_ylabel()
    assert "[µm]" in by["y.tracking_error"].get_ylabel() and "r − x" in by["y.tracking_error"].get_ylabel()
    assert by["y.tracking_error"].get_xlabel() == "time [s]"
    assert by["xy.path"].get_xlabel() == "x [mm]" and by["xy.path"].get_ylabel() == "y [mm]"
    assert by["xy.path"].get_aspect() == 1.0
    assert by["xy.error"].get_aspect() == 1.0
    # reference, true and estimate on the top panel and on the path
    assert len(by["x.position"].get_lines()) == 3
    assert len(by["xy.path"].get_lines()) == 3


def test_the_xy_panels_use_their_width_and_show_both_errors(xy_run):
    rec = recording.read(xy_run[0])
    fig = plot.figure(rec)
    fig.draw_without_rendering()                 # the constrained layout and the aspect applied
    by = {ax.get_label(): ax for ax in fig.axes}
    path, cloud = by["xy.path"], by["xy.error"]
    assert path.get_title(loc="left").startswith("XY path: y against x")   # y is drawn over x
    # the path fills its panel: its limits are the data's with 5 % margins, not widened to the box
    # (they were widened in x and then y, leaving a circle the middle of its panel), and the
    # panel is as wide as the column (the error panel below fills it)
    for lim, data in ((path.get_xlim(), path.dataLim.intervalx), (path.get_ylim(), path.dataLim.intervaly)):
        assert lim[1] - lim[0] <= 1.15 * (data[1] - data[0]) + 1e-9, (lim, data)
    width_in = fig.get_size_inches()[0]
    assert path.get_position().width * width_in >= 0.9 * cloud.get_position().width * width_in
    assert cloud.get_position().width * width_in > 2.5
    # where the loop makes r = x̂, the two error clouds coincide: tracking is drawn on top, narrower
    est, trk = (next(ln for ln in cloud.get_lines() if ln.get_label().startswith(w))
                for w in ("estimate", "tracking"))
    assert trk.get_zorder() > est.get_zorder() and trk.get_markersize() < est.get_markersize()
    assert png_size_of(fig) == (1940, 800)


def png_size_of(fig) -> tuple[int, int]:
    w, h = fig.get_size_inches() * fig.dpi
    return round(w), round(h)


def test_titles_carry_the_same_numbers_as_the_run_summary(xy_run):
    path, summary = xy_run
    fig = plot.figure(recording.read(path))
    for name in ("x", "y"):
        want = summary["axes"][name]
        got = fig.stats[name]
        # the recording holds 9 significant digits; the statistics use every enabled row
        assert got.samples == want["samples"]
        for key, ours in (("estimate_error_rms_m", got.estimate_rms_m),
                          ("estimate_error_max_m", got.estimate_max_m),
                          ("tracking_error_rms_m", got.tracking_rms_m),
                          ("tracking_error_max_m", got.tracking_max_m),
                          ("accuracy_percent", got.accuracy_percent)):
            assert ours == pytest.approx(want[key], rel=1e-4), key
        title = next(ax for ax in fig.axes if ax.get_label() == f"{name}.position").get_title(loc="left")
        assert f"axis {name}" in title
        assert plot._um(want["estimate_error_rms_m"]) in title
        assert plot._um(want["tracking_error_max_m"]) in title
        assert f"{want['accuracy_percent']:.2f} %" in title


def test_default_window_is_the_enabled_part(xy_run):
    rec = recording.read(xy_run[0])
    fig = plot.figure(rec)
    t = rec.find("t", None)
    on = rec.find("enabled", "x") > 0.5
    left, right = fig.axes[0].get_xlim()
    assert left == pytest.approx(t[on][0]) and right == pytest.approx(t[on][-1])
    assert left > 0.04              # the 50 ms settle before enabling is not shown
    assert "(enabled part)" in fig._suptitle.get_text()


def test_from_to_picks_a_window_and_the_statistics_follow_it(xy_run):
    rec = recording.read(xy_run[0])
    whole = plot.figure(rec)
    t_on = float(rec.find("t", None)[np.argmax(rec.find("enabled", "x") > 0.5)])
    a, b = round(t_on + 0.1, 4), round(t_on + 0.3, 4)     # on the sample grid
    part = plot.figure(rec, t_from=a, t_to=b)
    assert part.axes[0].get_xlim() == pytest.approx((a, b))
    assert part.stats["x"].samples == 2001
    assert part.stats["x"].estimate_max_m <= whole.stats["x"].estimate_max_m


def test_one_axis_and_no_xy(xy_run):
    rec = recording.read(xy_run[0])
    assert labels(plot.figure(rec, axis="y")) == [f"y.{p}" for p in TIME_PANELS]
    assert "xy.path" not in labels(plot.figure(rec, xy=False))
    with pytest.raises(VcmdError, match="--axis y picks one"):
        plot.figure(rec, axis="y", xy=True)


def test_a_fault_is_marked_and_its_aftermath_shown(fault_run):
    path, summary = fault_run
    rec = recording.read(path)
    fig = plot.figure(rec)
    t_fault = summary["faults"][0]["t_s"]
    fl = plot.faults(rec.find("enabled", "x"), rec.find("t", None))
    assert fl.times_s == [pytest.approx(t_fault)]
    assert "FAULT" in fig._suptitle.get_text() and f"{t_fault:.4f}" in fig._suptitle.get_text()
    # the window runs on past the fault to the end of the recording, where the stage was free
    assert fig.axes[0].get_xlim()[1] == pytest.approx(rec.find("t", None)[-1])
    for ax in fig.axes[:6]:
        marks = [ln for ln in ax.get_lines() if list(ln.get_xdata()) == [t_fault, t_fault]]
        assert marks, f"no fault line on {ax.get_label()}"
    # the statistics stay those of the enabled rows, as vcmd run reports them
    assert fig.stats["x"].samples == summary["axes"]["x"]["samples"]
    assert fig.stats["x"].tracking_max_m == pytest.approx(summary["axes"]["x"]["tracking_error_max_m"],
                                                          rel=1e-4)


def test_foreign_recordings_get_what_their_columns_allow(tmp_path, xy_run):
    src = recording.read(xy_run[0])
    t, x = src.find("t", None), src.find("x", "x")
    only_x = tmp_path / "est.csv"
    recording.write_columns(only_x, ["t_s", "x_m"], [t, x])          # what vcmd estimate writes
    fig = plot.figure(recording.read(only_x))
    assert labels(fig) == ["position.position"]
    assert "t_s, x_m" in fig.axes[0].get_title(loc="left")

    bench = tmp_path / "bench.csv"
    recording.write_columns(bench, ["t", "v", "i", "x"], [t, src.find("v", "x"), src.find("i", "x"), x])
    fig = plot.figure(recording.read(bench))
    assert labels(fig) == ["position.position", "position.voltage", "position.current"]
    assert fig.axes[1].get_ylabel() == "coil voltage v [V]"
    assert fig.axes[0].get_xlim()[0] == pytest.approx(0.0)     # no enabled column: all of it


def test_without_a_true_position_the_following_error_is_shown(tmp_path, xy_run):
    src = recording.read(xy_run[0])
    data = src.data.copy()
    for axis in ("x", "y"):
        data[:, src.columns.index(f"{axis}.x_m")] = np.nan          # hardware without an encoder
    fig = plot.figure(Recording(str(tmp_path / "noenc.csv"), src.columns, data))
    assert labels(fig) == ["x.position", "x.following_error", "y.position", "y.following_error",
                           "xy.path", "xy.error"]
    assert fig.stats["x"].estimate_rms_m is None and fig.stats["x"].following_rms_m > 0


# -- decimation and big recordings --------------------------------------------------------------

def test_envelope_keeps_every_extreme():
    t = np.arange(100_000) * 1e-4
    y = np.sin(t)
    y[12_345] = 7.0
    y[54_321] = -9.0
    y[100:200] = np.nan
    tt, yy = plot.envelope(t, y, 500)
    assert len(tt) == len(yy) == 1000
    assert np.nanmax(yy) == 7.0 and np.nanmin(yy) == -9.0
    assert np.all(np.diff(tt) >= 0)
    short_t, short_y = plot.envelope(t[:800], y[:800], 500)
    assert len(short_y) == 800            # nothing to gain: drawn as it is


def big_recording(rows: int) -> Recording:
    """A two-axis circle of ``rows`` rows at 10 kHz, with one 50 µm spike in x's estimate."""
    cols = telemetry.header(["x", "y"])
    data = np.zeros((rows, len(cols)))
    t = np.arange(rows) * 1e-4
    data[:, 0] = t
    rng = np.random.default_rng(1)
    for k, phase in enumerate((0.0, math.pi / 2)):
        base = 1 + k * len(telemetry.AXIS_COLUMNS)
        r = 1e-3 * np.sin(2 * math.pi * 0.15 * t + phase)
        x = r + 1e-6 * rng.standard_normal(rows)
        data[:, base + telemetry.R] = r
        data[:, base + telemetry.X] = x
        data[:, base + telemetry.XHAT] = x + 2e-7 * rng.standard_normal(rows)
        data[:, base + telemetry.ENABLED] = 1.0
    data[rows // 3, 1 + telemetry.XHAT] += 50e-6
    return Recording("big.csv", cols, data)


def test_millions_of_rows_plot_quickly_and_the_statistics_see_every_row(tmp_path):
    rec = big_recording(2_000_000)
    plot.require_matplotlib()          # the import is a fixed cost, not the plot's
    start = time.perf_counter()
    fig = plot.figure(rec)
    plot.save(fig, tmp_path / "big.png")
    elapsed = time.perf_counter() - start
    assert elapsed < 20.0, f"{elapsed:.1f} s for 2 million rows"
    err = rec.data[:, 1 + telemetry.XHAT] - rec.data[:, 1 + telemetry.X]
    assert fig.stats["x"].estimate_max_m == pytest.approx(np.abs(err).max())
    assert fig.stats["x"].estimate_rms_m == pytest.approx(math.sqrt(np.mean(err ** 2)))
    drawn = next(ax for ax in fig.axes if ax.get_label() == "x.estimate_error").get_lines()[0]
    assert len(drawn.get_xdata()) < 5000                           # decimated for drawing ...
    assert np.nanmax(drawn.get_ydata()) == pytest.approx(np.abs(err).max() * 1e6)   # ... spike kept
    assert png_size(tmp_path / "big.png") == (1940, 800)


# -- the command line ---------------------------------------------------------------------------

def test_cli_writes_a_png_of_the_expected_size(tmp_path, xy_run):
    out = tmp_path / "liss.png"
    done = run_cli_here("plot", str(xy_run[0]), "-o", str(out))
    assert done.returncode == 0, done.stderr
    assert done.stderr == ""
    # one line on stdout: the file, and what it shows (the axes, the XY path, the enabled rows)
    rec = recording.read(xy_run[0])
    t_on = rec.find("t", None)[rec.find("enabled", "x") > 0.5]
    line = re.fullmatch(rf"wrote {re.escape(str(out))} \(axes x, y and the XY path, {len(t_on)} rows "
                        r"from (\S+) to (\S+) s\)\n", done.stdout)
    assert line, done.stdout
    assert [float(g) for g in line.groups()] == pytest.approx([t_on[0], t_on[-1]])
    assert png_size(out) == (1940, 800)        # 19.4 x 8 in at the default 100 dpi
    small = tmp_path / "x.png"
    done = run_cli_here("plot", str(xy_run[0]), "-o", str(small), "--axis", "x", "--dpi", "50",
                   "--from", "200ms", "--to", "0.4")
    assert done.returncode == 0, done.stderr
    assert png_size(small) == (500, 375)       # one axis: 10 x 7.5 in
    assert re.fullmatch(rf"wrote {re.escape(str(small))} \(axis x, 2001 rows from 0\.20*0 to 0\.40*0 s\)\n",
                        done.stdout), done.stdout


@pytest.mark.parametrize("ext, magic", [("pdf", b"%PDF"), ("svg", b"<?xml")])
def test_cli_writes_pdf_and_svg(tmp_path, xy_run, ext, magic):
    out = tmp_path / f"fig.{ext}"
    done = run_cli_here("plot", str(xy_run[0]), "-o", str(out), "--no-xy")
    assert done.returncode == 0, done.stderr
    assert out.read_bytes().startswith(magic)


def test_cli_notes_a_partial_last_line(tmp_path, xy_run):
    cut = tmp_path / "cut.csv"
    text = xy_run[0].read_text(encoding="ascii")
    cut.write_text(text[: len(text) - 40], encoding="ascii")        # killed mid-line
    done = run_cli_here("plot", str(cut), "-o", str(tmp_path / "cut.png"))
    assert done.returncode == 0, done.stderr
    assert "partial line" in done.stderr
    assert (tmp_path / "cut.png").exists()


def one_line_error(done: subprocess.CompletedProcess, *needles: str) -> None:
    assert done.returncode == 1, done.stderr
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("vcmd: error: "), done.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize("args, needles", [
    (["missing.csv"], ["missing.csv", "no such file"]),
    (["{rec}", "--axis", "z"], ["no axis 'z'", "x, y"]),
    (["{rec}", "--axis", "x", "--xy"], ["--xy needs two axes"]),
    (["{rec}", "--from", "5"], ["fewer than two rows"]),
    (["{rec}", "--from", "0.4", "--to", "0.2"], ["must be before"]),
    (["{rec}", "--from", "2Hz"], ["--from", "expected a time"]),
    (["{rec}", "--dpi", "0"], ["--dpi"]),
])
def test_cli_input_errors_are_one_line(tmp_path, xy_run, args, needles):
    args = [a.replace("{rec}", str(xy_run[0])) for a in args]
    out = tmp_path / "fig.png"
    one_line_error(run_cli_here("plot", *args, "-o", str(out)), *needles)
    assert not out.exists()


@pytest.mark.parametrize("output, needles", [
    ("fig.jpg", ["unsupported figure format '.jpg'", ".png, .pdf, .svg"]),
    ("fig", ["unsupported figure format"]),
    ("no/such/dir/fig.png", ["cannot write the figure", "no directory"]),
    ("adir.png", ["cannot write the figure", "is a directory"]),
])
def test_cli_output_errors_are_one_line(tmp_path, xy_run, output, needles):
    (tmp_path / "adir.png").mkdir()
    start = time.perf_counter()
    done = run_cli_here("plot", str(xy_run[0]), "-o", str(tmp_path / output))
    one_line_error(done, *needles)
    assert time.perf_counter() - start < 30
    assert sorted(p.name for p in tmp_path.iterdir()) == ["adir.png"]     # nothing left behind


def test_cli_help_teaches():
    done = run_cli_here("plot", "--help")
    assert done.returncode == 0
    for needle in ("estimate error", "tracking error", "XY path", "--from", "--no-xy", "examples:",
                   "vcmd[plot]", ".pdf"):
        assert needle in done.stdout, needle


# -- no matplotlib, no cost ---------------------------------------------------------------------

def python(code: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True,
                          timeout=120)


def test_importing_vcmd_plot_and_the_cli_does_not_import_matplotlib():
    done = python("import sys, vcmd.plot, vcmd.cli.main as m; m._parser(); "
                  "print('matplotlib' in sys.modules)")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"


def test_without_matplotlib_the_error_says_what_to_install(xy_run, tmp_path):
    code = ("import sys; sys.modules['matplotlib'] = None; sys.modules['matplotlib.figure'] = None\n"
            "from vcmd.cli.main import main\n"
            f"sys.exit(main(['plot', {str(xy_run[0])!r}, '-o', {str(tmp_path / 'f.png')!r}]))")
    done = python(code)
    one_line_error(done, "install vcmd[plot]")
    assert not (tmp_path / "f.png").exists()


def test_disabled_spans_are_what_is_greyed():
    t = np.arange(10) * 0.1
    on = np.array([0, 0, 1, 1, 1, 0, 0, 1, 1, 0], dtype=bool)
    assert plot.disabled_spans(on, t) == [pytest.approx((0.0, 0.2)), pytest.approx((0.5, 0.7)),
                                          pytest.approx((0.9, 0.9))]
    assert plot.disabled_spans(np.ones(5, dtype=bool), t[:5]) == []


def test_from_zero_shows_the_settle_time_greyed(xy_run):
    rec = recording.read(xy_run[0])
    fig = plot.figure(rec, t_from=0.0)
    top = fig.axes[0]
    assert top.get_xlim()[0] == pytest.approx(0.0)
    assert len(top.patches) == 1                     # the disabled settle span before enabling
    assert "(enabled part)" not in fig._suptitle.get_text()
    assert fig.stats["x"].samples == 5000            # statistics still only on enabled rows


@pytest.mark.parametrize("text, needle", [
    ("t_s,x_mm\n0,1\n0.1,2\n", "not in SI units"),
    ("t_s,u_A\n0,1\n0.1,2\n", "nothing to plot"),
    ("t_s,x_m\n0,1\n0.2,2\n0.1,3\n", "time does not increase"),
    ("t_s,x_m\n0,1\n", "at least two rows"),
])
def test_cli_unusable_recordings_are_one_line_errors(tmp_path, text, needle):
    rec = tmp_path / "odd.csv"
    rec.write_text(text, encoding="ascii")
    one_line_error(run_cli_here("plot", str(rec), "-o", str(tmp_path / "odd.png")), needle)
    assert not (tmp_path / "odd.png").exists()
