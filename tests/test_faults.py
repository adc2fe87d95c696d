"""Every injected fault on the simulator ends latched on the right axis, in its documented ticks,
with the amplifier command exactly zero from the fault tick on and the recording complete.

The table in docs/faults.md is these cases on one scan (CASES, with the recording checked) and
over a spread of scans (SPREAD_CASES, whose budgets are the table's), at 10 kHz.
"""

from __future__ import annotations

import json

import numpy as np
import yaml
import pytest

from vcmd import config, recording
from vcmd.errors import ConfigError
from vcmd.job import resolve_scan, run_job

from .conftest import SMALL_XY, assert_outputs_zero_from, run_cli

SCAN = "circle:diameter=2mm,frequency=1Hz,ramp=0.1s"   # both axes move: a fault on either shows
AT_S = 0.6                                      # after settle (0.39 s) and the scan's ramp-in
DT = 1e-4

# -- the spread (issue 16): budgets that hold on any motion ----------------------------------------
#: hold, a slow and a fast circle, a Lissajous, a raster (benchmarks/fault_spread.py runs these)
SPREAD = {"hold": "hold", "circle": "circle:diameter=2mm,frequency=0.15Hz",
          "circle1": "circle:diameter=2mm,frequency=1Hz,ramp=0.1s",
          "lissajous": "lissajous:amplitude=0.8mm,fx=3Hz,fy=2Hz",
          "raster": "raster:width=2mm,height=1mm,lines=10,frequency=1Hz"}
#: injection times: after the settle and ramp-in, 0.8371 s mid-acceleration on the Lissajous
SPREAD_TIMES = (0.6, 0.8371, 1.3717)
SPREAD_RUN_S = 1.6
#: kind, extra keys, the causes it may latch as, its budget over the spread [ticks], the scans
#: where it is not promised (it may not latch there: docs/faults.md says what the stage does).
#: A budget is the worst of benchmarks/fault_spread.py (5 scans x 2 axes x 3 times) plus about
#: 20 % (docs/faults.md, "Over a spread of motions").
SPREAD_CASES = [
    ("stuck", "", ("external force implausible", "model inconsistent", "stage not moving"), 4300, ("hold",)),
    ("open_coil", "", ("amplifier saturated", "external force implausible"), 30, ("hold",)),
    ("shorted_coil", "", ("external force implausible",), 120, ("hold",)),
    # (flipped at a zero crossing of the current, it reads as a supply short of the demand: 1 in 30)
    ("current_sign_flip", "", ("current off its command", "supply lost"), 150, ("hold",)),
    ("offset_step", ", offset_v: 0.5", ("external force implausible",), 20, ()),
    ("nan_reading", "", ("reading not a number",), 0, ()),
    ("out_of_range", "", ("reading out of range",), 0, ()),
    ("daq_timeout", "", ("daq timeout",), 0, ()),
    # (a frozen converter also leaves innovations of one sign: the force-step detector, 5 in 24)
    ("frozen", "", ("frozen reading", "external force implausible"), 100, ()),
    ("supply_collapse", ", supply_v: 0.5", ("supply lost",), 0, ()),
    ("disturbance", ", force_n: 20.0", ("external force implausible",), 30, ()),
]

#: each fault's budget [ticks], the same on every scan
BUDGET = {c[0]: c[3] for c in SPREAD_CASES}

#: docs/faults.md's table, on SCAN at AT_S: kind, axis, extra keys, the cause latched first
_TABLE = {"stuck": ("x", "external force implausible"), "open_coil": ("y", "amplifier saturated"),
          "shorted_coil": ("x", "external force implausible"), "current_sign_flip": ("y", "current off its command"),
          "offset_step": ("x", "external force implausible"), "nan_reading": ("y", "reading not a number"),
          "out_of_range": ("x", "reading out of range"), "daq_timeout": ("y", "daq timeout"),
          "frozen": ("x", "frozen reading"),
          "supply_collapse": ("y", "supply lost"),          # the amplifier reports it
          "disturbance": ("x", "external force implausible")}
CASES = [(kind, _TABLE[kind][0], extra, _TABLE[kind][1]) for kind, extra, *_ in SPREAD_CASES]


def faulted_config(kind: str, channel: str, extra: str = "", at_s: float = AT_S, protection: str = "") -> str:
    fault = f"    faults: [{{kind: {kind}, channel: {channel}, at_s: {at_s}{extra}}}]\n"
    text = SMALL_XY.replace("    seed: 1", "    seed: 1\n" + fault.rstrip("\n"), 1)
    if protection:
        text = text.replace("following_error_m: 0.0005}", "following_error_m: 0.0005}\n"
                            f"    protection: {protection}")
    return text


def run_faulted(text: str, tmp_path, scan: str = SCAN, duration: float = 1.0):
    cfg = config.loads(text)
    out = tmp_path / "rec.csv"
    result = run_job(cfg, resolve_scan(cfg, scan, duration), record=str(out))
    return result, recording.read(out)


@pytest.mark.parametrize("kind,axis,extra,cause", CASES, ids=[c[0] for c in CASES])
def test_injected_fault_latches_in_budget_with_outputs_zero(kind, axis, extra, cause, tmp_path):
    budget = BUDGET[kind]
    result, rec = run_faulted(faulted_config(kind, axis, extra), tmp_path)
    assert result.faults, f"{kind}: not detected"
    # the first fault of this axis has the cause, and nothing tripped earlier (a device's
    # timeout trips every axis it serves, in the same tick)
    first = next(f for f in result.faults if f.axis == axis)
    assert first.cause == cause and first.tick == result.faults[0].tick, str(result.faults[0])
    start = int(round(AT_S / DT))
    assert 0 <= first.tick - start <= budget, f"{kind}: detected after {first.tick - start} ticks"
    assert np.any(rec.find("u", axis)[:first.tick] != 0.0)   # it was driving before
    assert_outputs_zero_from(first.tick, rec, result.summary)


FORCE_OFF = "estimator: {kind: kalman, track_force: false"


@pytest.mark.parametrize("kind,axis,extra", [("stuck", "x", ""), ("shorted_coil", "x", ""),
                                              ("offset_step", "x", ", offset_v: 0.5")])
def test_the_force_step_detector_does_not_hide_a_fault(kind, axis, extra, tmp_path):
    """track_force explains one-signed innovations with a force: a stuck stage or a coil with no
    force looks like a large one. They still latch within the budget, as "model inconsistent" or
    as the step measured beyond estimator.force_step_max_n, "external force implausible"
    (measured: in 0-5 ticks)."""
    text = faulted_config(kind, axis, extra)
    assert "track_force" not in text                      # (the shipped default: on)
    result, rec = run_faulted(text, tmp_path)
    first = next(f for f in result.faults if f.axis == axis)
    assert first.cause in ("model inconsistent", "external force implausible"), str(first)
    assert first.tick == result.faults[0].tick
    assert 0 <= first.tick - int(round(AT_S / DT)) <= 300
    assert_outputs_zero_from(first.tick, rec, result.summary)


def test_a_cable_pull_is_found_and_pushed_back():
    """A 0.2 N pull held on x: without track_force the estimate never sees it (the stage sits
    54 um off and rings); with it the step is found in its first ms and the loop holds x."""
    pull = "    faults: [{kind: disturbance, channel: x, at_s: 1.5, duration_s: 1.0, force_n: 0.2}]"
    worst = {}
    for on in (False, True):
        text = SMALL_XY.replace("    seed: 1", "    seed: 1\n" + pull, 1)
        if not on:
            text = text.replace("estimator: {kind: kalman", FORCE_OFF)
        cfg = config.loads(text)
        result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 3.0))
        assert result.faults == []
        worst[on] = result.summary["axes"]["x"]["tracking_error_max_m"]
    assert worst[False] > 60e-6
    assert worst[True] < 20e-6


def test_a_cable_pull_just_after_the_enable_is_found():
    """A 0.2 N pull on x 30 ms after the loop enables (0.39 s on this config; the enable resets
    the estimator, the stage at rest). At a reset the force-step detector is held while dR's first
    blocks show whether R is off. For 70 ms that hid every pull beginning within it: 101 um RMS,
    the pull never found and its end folded in for good. Held for three 10 ms blocks now
    (DR_PRESUMED_S), the pull is found: 2.7 um (benchmarks/pull_onsets.py)."""
    pull = "    faults: [{kind: disturbance, channel: x, at_s: 0.42, duration_s: 1.0, force_n: 0.2}]"
    cfg = config.loads(SMALL_XY.replace("    seed: 1", "    seed: 1\n" + pull, 1))
    result = run_job(cfg, resolve_scan(cfg, "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", 3.0), virtual=True)
    assert result.faults == [], str(result.faults[0])
    assert result.summary["axes"]["x"]["estimate_error_rms_m"] < 5e-6


def test_forces_that_add_up_past_a_bench_s_are_a_fault():
    """Steps of 0.45 N on x, 0.3 s apart, held: each is found, measured and folded in, and the
    loop holds the stage within 14 um (measured) while the force found adds up to 1.8 N; the
    fifth brings it to 2.25 N, past estimator.force_step_max_n (2 N), and that is "external
    force implausible" within 30 ms: a stuck stage on a slow scan can look like such a series."""
    for count, faulted in ((4, False), (5, True)):
        steps = "".join(f"\n      - {{kind: step, channel: x, at_s: {0.6 + 0.3 * k:.1f}, force_n: 0.45}}"
                        for k in range(count))
        cfg = config.loads(SMALL_XY.replace("    seed: 1", "    seed: 1\n    disturbances:" + steps, 1))
        result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 2.4))
        if not faulted:
            assert result.faults == [], str(result.faults[0])
            assert result.summary["axes"]["x"]["tracking_error_max_m"] < 20e-6
            continue
        first = result.faults[0]
        assert (first.axis, first.cause) == ("x", "external force implausible"), str(first)
        assert 0 <= first.tick - int(round(1.8 / DT)) <= 300, str(first)


SPREAD_SCANS = tuple(SPREAD[name] for name in ("circle1", "lissajous", "raster"))   # the moving, brisk ones


#: the simulated amplifier without its own undervoltage report: vcmd's amplifier check alone
SILENT_AMPLIFIER = ("amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0}",
                    "amplifier: {bandwidth_hz: 2000.0, supply_v: 24.0, undervoltage_fraction: 0.0}")


@pytest.mark.parametrize("scan", SPREAD_SCANS)
def test_a_collapsed_supply_is_named_before_the_stage_leaves_its_path(scan, tmp_path):
    """The amplifier check (docs/faults.md) on the faults it is for, with an amplifier that
    reports nothing itself, over moving scans, on x (mid-acceleration on the Lissajous) and on y
    (benchmarks/fault_spread.py runs three times on each, and a hold and a slow circle): each
    latches as its own cause while the stage is still within 2 um of its path. A supply
    collapsed while the demand is below what it can still drive (55 mA at 0.5 V) does no harm
    yet, and is found when the demand passes it: the ticks vary (4 to ~2200 measured), the
    excursion does not (0.5 um at most)."""
    for kind, extra, causes in (("supply_collapse", ", supply_v: 0.5", ("supply lost",)),
                                # (an open coil while the demand is small, or at a zero crossing of the
                                # current: the model check or the force-step detector may be first)
                                ("open_coil", "", ("amplifier saturated", "model inconsistent",
                                                   "external force implausible"))):
        for axis, at_s in (("x", 0.8371), ("y", 1.3717)):
            text = faulted_config(kind, axis, extra, at_s=at_s).replace(*SILENT_AMPLIFIER)
            assert SILENT_AMPLIFIER[1] in text
            cfg = config.loads(text)
            out = tmp_path / "rec.csv"
            result = run_job(cfg, resolve_scan(cfg, scan, 1.6), record=str(out))
            first = next(f for f in result.faults if f.axis == axis)
            assert first.cause in causes, (kind, axis, at_s, str(first))
            rec = recording.read(out)
            k0 = int(round(at_s / DT))
            path_error = rec.find("x", axis)[k0:first.tick + 1] - rec.find("r", axis)[k0:first.tick + 1]
            assert np.max(np.abs(path_error)) < 2e-6, (kind, axis, at_s, first.tick - k0)


def test_an_amplifier_that_reports_undervoltage_is_believed_in_the_tick_it_says_so(tmp_path):
    """An amplifier with its own undervoltage monitor (the simulator's, as a drive's EMCY 0x3220
    or a board's supply flag) is heard the tick it reports: "supply lost" on that axis, 0 ticks
    after the drop (on every scan of the spread: test_every_fault_is_caught_within_its_budget_
    on_any_motion), outputs zero from that tick, and nothing else latched: the report leaves the
    tick's reading in the recording."""
    for axis in "xy":
        cfg = config.loads(faulted_config("supply_collapse", axis, ", supply_v: 0.5", at_s=0.8371))
        out = tmp_path / "rec.csv"
        result = run_job(cfg, resolve_scan(cfg, "lissajous:amplitude=0.8mm,fx=3Hz,fy=2Hz", 1.2), record=str(out))
        first = result.faults[0]
        assert (first.axis, first.cause) == (axis, "supply lost"), str(first)
        assert len(result.faults) == 1, [str(f) for f in result.faults]   # nothing else: the sample was good
        assert "amplifier undervoltage, supply 0.5 V of 24 V" in first.detail, first.detail
        assert first.tick == int(round(0.8371 / DT))
        rec = recording.read(out)
        assert_outputs_zero_from(first.tick, rec, result.summary)
        assert np.isfinite(rec.find("v", axis)[first.tick])     # the report kept that tick's sample


@pytest.mark.parametrize("kind,extra,causes,budget,unpromised", SPREAD_CASES, ids=[c[0] for c in SPREAD_CASES])
def test_every_fault_is_caught_within_its_budget_on_any_motion(kind, extra, causes, budget, unpromised):
    """Each fault on every scan of the spread, on x and on y, at two of the three injection
    times (rotating, so each scan sees two and the spread all three; the benchmark runs all
    six per scan): it latches on its axis, as one of its causes, within its budget, wherever
    it is promised. Where it is not (a stuck stage while the path hardly moves), it may go
    unlatched, but never as another cause."""
    for n, (name, scan) in enumerate(SPREAD.items()):
        for m, axis in enumerate("xy"):
            at_s = SPREAD_TIMES[(n + m) % 3]
            cfg = config.loads(faulted_config(kind, axis, extra, at_s=at_s))
            result = run_job(cfg, resolve_scan(cfg, scan, SPREAD_RUN_S), virtual=True)
            first = next((f for f in result.faults if f.axis == axis), None)
            where = f"{kind} on {axis} at {at_s} s, {name}"
            if first is None:
                assert name in unpromised, f"{where}: not latched in {SPREAD_RUN_S} s"
                continue
            assert first.cause in causes and first.tick == result.faults[0].tick, f"{where}: {first}"
            ticks = first.tick - int(round(at_s / DT))
            assert 0 <= ticks <= budget or name in unpromised, f"{where}: {ticks} ticks, budget {budget}"


def test_cli_json_shows_a_config_injected_fault(write_config):
    path = write_config(faulted_config("open_coil", "y"))
    proc = run_cli("run", str(path), "--scan", SCAN, "--duration", "1", "--json")
    assert proc.returncode == 3, proc.stderr
    summary = json.loads(proc.stdout)
    first = summary["faults"][0]
    assert first["axis"] == "y" and first["cause"] == "amplifier saturated"
    assert 0 <= first["tick"] - int(round(AT_S / DT)) <= 20


def test_fault_that_ends_leaves_the_axis_latched(tmp_path):
    """A glitch that clears by itself still latches: only an explicit clear resets a fault."""
    result, rec = run_faulted(faulted_config("nan_reading", "x", ", duration_s: 0.0002"), tmp_path)
    assert [f.cause for f in result.faults] == ["reading not a number"]
    assert_outputs_zero_from(result.faults[0].tick, rec, result.summary)


def test_i2t_trips_on_a_coil_run_over_its_rating(tmp_path):
    text = SMALL_XY.replace("following_error_m: 0.0005}", "following_error_m: 0.0005}\n"
                            "    protection: {rated_current_a: 0.1, thermal_time_constant_s: 0.05}", 1)
    result, rec = run_faulted(text, tmp_path, scan="sine:axis=x,amplitude=2.5mm,frequency=1Hz")
    first = result.faults[0]
    assert (first.axis, first.cause) == ("x", "coil I2t")
    assert_outputs_zero_from(first.tick, rec, result.summary)


def test_over_speed_trips(tmp_path):
    text = SMALL_XY.replace("following_error_m: 0.0005}", "following_error_m: 0.0005}\n"
                            "    protection: {max_velocity_m_per_s: 0.003}", 1)
    result, rec = run_faulted(text, tmp_path, scan="sine:axis=x,amplitude=1mm,frequency=1Hz")
    first = result.faults[0]
    assert (first.axis, first.cause) == ("x", "over-speed")
    assert_outputs_zero_from(first.tick, rec, result.summary)


SLOW_CIRCLE = SPREAD["circle"]


@pytest.mark.parametrize("kind,extra,causes,budget,unpromised", SPREAD_CASES, ids=[c[0] for c in SPREAD_CASES])
def test_on_a_hold_off_rest_every_fault_is_caught_within_its_budget(kind, extra, causes, budget, unpromised):
    """The spread's hold is at rest: no current and no motion, so a stuck stage, an open or a
    shorted coil and a reversed sensor change nothing there, and are not latched (harmless, found
    at the first move). Held 1 mm off rest, where the flexure needs 0.42 A, each is caught like
    every other fault, within the budget it has on the moving scans (measured: stuck 539 ticks,
    the others 0-12)."""
    at_s = 1.2
    cfg = config.loads(faulted_config(kind, "x", extra, at_s=at_s))
    result = run_job(cfg, resolve_scan(cfg, "hold:position=1mm", 2.0), virtual=True)
    first = next((f for f in result.faults if f.axis == "x"), None)
    assert first is not None, f"{kind}: not latched while holding 1 mm off rest"
    assert first.cause in causes and first.tick == result.faults[0].tick, str(first)
    assert 0 <= first.tick - int(round(at_s / DT)) <= budget, str(first)


@pytest.mark.parametrize("axis,at_s", [("x", 4.0), ("y", 2.5)])
def test_a_stage_stuck_on_the_slow_circle_is_found_by_the_motion_check(axis, at_s, tmp_path):
    """On the 2 mm, 0.15 Hz circle a stuck stage leaves under 9 mV of missing back-EMF, and a
    change of R fits it as well as a step over the force-step detector's 51 ms: x at 4 s and y
    at 2.5 s went unlatched for good before the motion check (docs/faults.md). Over its 0.5 s
    window R cannot take it up where the current changes sign: "stage not moving" in 12,905 and
    10,905 ticks (measured); and with the check switched off, nothing latches in the same time."""
    for on in (True, False):
        text = faulted_config("stuck", axis, at_s=at_s,
                              protection="" if on else "{unsafe_disable_motion_check: true}")
        result, rec = run_faulted(text, tmp_path, scan=SLOW_CIRCLE, duration=at_s + 1.8)
        first = next((f for f in result.faults if f.axis == axis), None)
        if not on:
            assert first is None, str(first)
            continue
        assert first is not None and first.cause == "stage not moving", str(result.faults)
        assert "of the motion the model predicts" in first.detail
        assert 0 < first.tick - int(round(at_s / DT)) <= 15_000
        assert_outputs_zero_from(first.tick, rec, result.summary)


def test_a_cable_pull_is_not_taken_for_a_stage_that_stopped():
    """A 0.5 N pull on the slow circle moves the stage 136 um in ms, a motion the model lacks
    until the force-step detector has measured it: the motion check compares the back-EMF with
    the estimate's motion, the step as measured in it, and does not trip (it did, at 50 ms into
    the pull, against the model's motion alone). Nor does a hold, where the estimate's only
    motion is its answer to the current sensor's noise."""
    pull = "    faults: [{kind: disturbance, channel: x, at_s: 1.5, duration_s: 1.0, force_n: 0.5}]"
    cfg = config.loads(SMALL_XY.replace("    seed: 1", "    seed: 1\n" + pull, 1))
    result = run_job(cfg, resolve_scan(cfg, SLOW_CIRCLE, 3.5))
    assert result.faults == [], str(result.faults[0])
    cfg = config.loads(SMALL_XY)
    result = run_job(cfg, resolve_scan(cfg, "hold", 3.0))
    assert result.faults == [], str(result.faults[0])


def test_unsafe_key_switches_the_model_check_off(tmp_path):
    text = faulted_config("stuck", "x", protection="{unsafe_disable_model_check: true}")
    result, _ = run_faulted(text, tmp_path, duration=0.5)
    assert "model inconsistent" not in [f.cause for f in result.faults]


@pytest.mark.parametrize("protection,words", [
    ("{model_check_sigma: 1000}", "must be <= 20"),
    ("{max_velocity_m_per_s: 1000.0}", "must be <= 10"),
    ("{frozen_reading_s: 100}", "must be <= 1"),
    ("{rated_current_a: 100}", "unsafe_disable_i2t"),
    ("{disable_model_check: true}", "unknown key"),
])
def test_a_protection_switched_off_without_unsafe_key_is_refused(protection, words):
    text = SMALL_XY.replace("following_error_m: 0.0005}", "following_error_m: 0.0005}\n"
                            f"    protection: {protection}", 1)
    with pytest.raises(ConfigError) as info:
        config.loads(text, file="cfg.yaml")
    assert words in str(info.value) and "protection" in str(info.value)
    assert "\n" not in str(info.value)


@pytest.mark.parametrize("fault,words", [
    ("{kind: open_coil, channel: z, at_s: 1}", "no channel 'z'"),
    ("{kind: opencoil, channel: x, at_s: 1}", "did you mean 'open_coil'"),
    ("{kind: open_coil, channel: x}", "missing required key"),
    ("{kind: open_coil, channel: x, at_s: -1}", "must be >= 0"),
    ("{kind: open_coil, channel: x, at_s: 1, when: 2}", "unknown key"),
])
def test_fault_injection_keys_are_validated(fault, words):
    text = SMALL_XY.replace("    seed: 1", f"    seed: 1\n    faults: [{fault}]", 1)
    with pytest.raises(ConfigError) as info:
        config.loads(text, file="cfg.yaml")
    assert words in str(info.value) and "faults" in str(info.value)


def test_inject_from_a_test_and_stall_sleeps_once(monkeypatch):
    """``SimDriver.inject`` is the test's way in. A stall only sleeps (real time only)."""
    from vcmd.controller import build_devices
    import vcmd.hal.sim as sim

    slept = []
    monkeypatch.setattr(sim.time, "sleep", slept.append)
    dev = build_devices(config.loads(SMALL_XY))["plant"]
    dev.inject("stall", "x", at_s=0.001, stall_s=0.02)
    dev.inject("daq_timeout", "y", at_s=0.002, duration_s=0.0001)
    dev.open()
    for _ in range(20):
        dev.read()
    assert slept == [0.02]
    from vcmd.errors import DaqTimeout
    with pytest.raises(DaqTimeout):
        dev.read()
    dev.read()                                   # the timeout lasted one tick
    with pytest.raises(ValueError):
        dev.inject("meteor", "x")


def test_recording_is_readable_after_a_crash_mid_line(tmp_path):
    """A SIGKILL can cut the last line: the reader drops it and keeps the rest."""
    result, rec = run_faulted(faulted_config("open_coil", "x"), tmp_path, duration=0.3)
    path = tmp_path / "rec.csv"
    raw = path.read_bytes()
    cut = tmp_path / "cut.csv"
    cut.write_bytes(raw[:len(raw) - 17])
    again = recording.read(cut)
    assert again.dropped_partial_line and len(again.data) == len(rec.data) - 1


def test_a_driver_timeout_is_one_fault_per_axis_it_serves(tmp_path):
    """The NaN placeholder the controller puts in for a failed read is not a second fault."""
    result, rec = run_faulted(faulted_config("daq_timeout", "y"), tmp_path, duration=0.3)
    assert sorted((f.axis, f.cause) for f in result.faults) == [("x", "daq timeout"), ("y", "daq timeout")]
    assert_outputs_zero_from(result.faults[0].tick, rec, result.summary)


def test_a_fault_has_the_recording_fsynced(tmp_path):
    """Nothing lost: the writer process fsyncs the recording once a fault is latched (not before)."""
    cfg = config.loads(SMALL_XY)
    healthy = run_job(cfg, resolve_scan(cfg, SCAN, 0.3), record=str(tmp_path / "ok.csv"))
    assert healthy.summary["recording_fsyncs"] == 0          # a healthy run never waits on the disk
    result, _ = run_faulted(faulted_config("open_coil", "x"), tmp_path, duration=0.3)
    assert result.summary["recording_fsyncs"] >= 1


@pytest.mark.parametrize("scan", ["step:amplitude=0.4mm", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz,ramp=50ms",
                                  "triangle:amplitude=1mm,frequency=2Hz"])
def test_hard_but_healthy_moves_do_not_trip(scan):
    """The model check's false-trip cases: corners and fast starts, where the current slews hard
    (docs/faults.md has the margins measured over 30 s of every trajectory)."""
    cfg = config.loads(SMALL_XY)
    result = run_job(cfg, resolve_scan(cfg, scan, 1.5))
    assert result.faults == []


@pytest.mark.parametrize("plant", [
    "channels: {x: {coil: {resistance_ohm: 9.373}}, y: {coil: {resistance_ohm: 9.373}}}",   # 3 % warm
    "heating: {thermal_resistance_k_per_w: 20.0, thermal_time_constant_s: 30.0}",          # warming
])
def test_a_warm_coil_is_not_a_faulty_model(plant):
    """A coil warmer than at commissioning: dR takes up the difference and the model check sees
    the innovation with dR's share removed, so the run goes on. (It judged the bias-free
    innovation, and tripped "model inconsistent" at 0.8 s for 3 % and at 5.0 s heating.)"""
    cfg = config.loads(SMALL_XY.replace("    seed: 1", "    seed: 1\n    " + plant, 1))
    result = run_job(cfg, resolve_scan(cfg, "circle:diameter=2mm,frequency=0.15Hz", 6.0))
    assert result.faults == []
    for axis in ("x", "y"):
        assert result.summary["axes"][axis]["tracking_error_rms_m"] < 1.5e-6


@pytest.mark.parametrize("rate_hz", [200, 500])
def test_at_low_rates_a_quiet_stage_is_not_taken_for_a_frozen_converter(rate_hz):
    """A stage held at rest repeats its (v, i) pair by chance in about 9 % of ticks. The 10 ms
    window alone was 2 samples at 200 Hz and 5 at 500 Hz, and tripped "frozen reading" on this
    healthy hold within seconds; the window is now 20 samples at least, and a frozen converter
    is still caught in it."""
    from vcmd.controller import FROZEN_MIN_TICKS

    text = SMALL_XY.replace("rate_hz: 10000 ", f"rate_hz: {rate_hz} ", 1)
    # the 10 kHz PID gains are not for these rates: feedforward holds the stage (the check is the point)
    text = text.replace("pid: {kp: 10900.0, ki: 270000.0, kd: 126.0,", "pid: {kp: 0.0, ki: 0.0, kd: 0.0,")
    cfg = config.loads(text)
    assert all(a.pid.kp == 0.0 for a in cfg.axes.values())
    result = run_job(cfg, resolve_scan(cfg, "hold", 60.0))
    assert result.faults == [], result.faults[0]
    faulted = config.loads(text.replace(
        "    seed: 1", "    seed: 1\n    faults: [{kind: frozen, channel: x, at_s: 0.6}]", 1))
    first = run_job(faulted, resolve_scan(faulted, "hold", 1.0)).faults[0]
    assert (first.axis, first.cause) == ("x", "frozen reading")
    assert FROZEN_MIN_TICKS - 1 <= first.tick - int(0.6 * rate_hz) <= FROZEN_MIN_TICKS + 1


@pytest.mark.parametrize("rate_hz", [1000, 2000])
def test_at_low_rates_hard_starts_do_not_trip_and_model_faults_still_do(rate_hz):
    """Below 5 kHz the sampled model misses more of L di while the current slews (a 0.25
    allowance tripped these starts at 1 and 2 kHz): the default allowance is 0.5 there."""
    text = SMALL_XY.replace("rate_hz: 10000 ", f"rate_hz: {rate_hz} ", 1)
    cfg = config.loads(text)
    for scan in ("circle:diameter=2mm,frequency=1Hz,ramp=0.1s", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz,ramp=50ms"):
        assert run_job(cfg, resolve_scan(cfg, scan, 1.0)).faults == [], scan
    for kind, causes in (("stuck", ("external force implausible", "model inconsistent")),
                         ("open_coil", ("amplifier saturated",)), ("current_sign_flip", ("current off its command",))):
        faulted = config.loads(text.replace("    seed: 1", f"    seed: 1\n    faults: [{{kind: {kind}, channel: x, at_s: 0.6}}]", 1))
        first = run_job(faulted, resolve_scan(faulted, SCAN, 1.0)).faults[0]
        assert first.axis == "x" and first.cause in causes, (kind, str(first))
        assert 0 <= first.tick - int(0.6 * rate_hz) <= 0.03 * rate_hz, kind     # within 30 ms, as at 10 kHz


def test_without_resistance_tracking_the_force_step_detector_still_finds_a_disturbance(tmp_path):
    """track_resistance: false. At a reset dR is presumed moving until it shows it is not (the
    force-step detector holds meanwhile), and an untracked dR never shows it: the 20 N step took
    285 ticks ("model inconsistent") instead of 12. Untracked, dR is not presumed to move."""
    text = faulted_config("disturbance", "x", ", force_n: 20.0").replace(
        "estimator: {kind: kalman", "estimator: {kind: kalman, track_resistance: false")
    assert "track_resistance: false" in text
    result, _ = run_faulted(text, tmp_path)
    first = result.faults[0]
    assert str(first.cause) == "external force implausible", str(first)
    assert 0 <= first.tick - int(round(AT_S / DT)) <= BUDGET["disturbance"]


def test_with_track_stiffness_a_stuck_stage_is_caught_as_with_dk_held():
    """A stage stuck on the 1 Hz circle at 1.37 s: with dk held the model check latches it in
    916 ticks (95 um of excursion). Its innovations are also evidence of a stiffness error (a
    stuck stage is a stiff one), and with track_stiffness dk starts on them while the step the
    force-step detector found is measured. That step was found before the evidence was warm, so
    it stands (a step dropped at dk's start took 1457 ticks and 293 um here; stop 29): the same
    ticks as with dk held."""
    ticks = {}
    for name, keys in (("held", {}), ("tracked", {"track_stiffness": True})):
        data = yaml.safe_load(faulted_config("stuck", "x", at_s=1.3717))
        for axis in data["axes"].values():
            axis["estimator"] = {**axis["estimator"], **keys}
        cfg = config.loads(yaml.safe_dump(data))
        result = run_job(cfg, resolve_scan(cfg, SPREAD["circle1"], SPREAD_RUN_S), virtual=True)
        first = next(f for f in result.faults if f.axis == "x")
        ticks[name] = first.tick - int(round(1.3717 / DT))
    assert ticks["tracked"] <= 1.05 * ticks["held"] + 5, ticks
