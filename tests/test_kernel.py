"""The compiled kernel (vcmd.kernel): one source, two modes, and the same numbers as the references.

* compiled and plain Python (``NUMBA_DISABLE_JIT=1``, in a subprocess) give the same telemetry,
  to 1e-12 (in practice to the bit);
* a block of virtual-time ticks inside the kernel gives what the same ticks one call at a time
  give, a fault included (its tick, cause and words);
* the PID equals simple-pid where the two are the same law (filterpy's KalmanFilter is held
  against the estimator in tests/test_estimators.py);
* the cause codes the kernel returns are FaultCause's.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from vcmd import config
from vcmd.kernel import tick as kt
from vcmd.pid import PID
from vcmd.supervisor import FaultCause
from vcmd.trajectory import parse_scan

from .conftest import ROOT, SMALL_XY
from .test_run import open_controller

#: a job whose rows both modes record: settle, enable, a circle's ramp-in and some of it
DUMP = """
import sys
import numpy as np
from vcmd import config
from vcmd.controller import Controller, build_devices
from vcmd.telemetry import Telemetry
from vcmd.trajectory import parse_scan
cfg = config.load(sys.argv[1])
devices = build_devices(cfg)
tel = Telemetry(list(cfg.axes), 4000, lossless=False)
ctl = Controller(cfg, devices, tel)
for d in devices.values():
    d.open()
for _ in range(ctl.settle_ticks):
    ctl.tick()
ctl.enable()
ctl.start_scan(parse_scan(sys.argv[2], list(cfg.axes)))
for _ in range(int(sys.argv[3])):
    ctl.tick()
np.save(sys.argv[4], tel.last_rows(3000))
"""


def _dump(tmp_path, cfg_path, spec, ticks, name, disable_jit):
    script = tmp_path / "dump.py"
    script.write_text(DUMP)
    out = tmp_path / f"{name}.npy"
    env = {**os.environ, "NUMBA_DISABLE_JIT": "1" if disable_jit else "0"}
    proc = subprocess.run([sys.executable, str(script), str(cfg_path), spec, str(ticks), str(out)],
                          env=env, capture_output=True, text=True, timeout=600, cwd=ROOT)
    assert proc.returncode == 0, proc.stderr
    return np.load(out)


@pytest.mark.parametrize("spec", ["circle:diameter=2mm,frequency=5Hz", "raster:width=1mm,height=0.5mm,lines=3,frequency=20Hz"])
def test_compiled_and_plain_python_record_the_same_rows(tmp_path, write_config, spec):
    cfg_path = write_config(SMALL_XY)
    plain = _dump(tmp_path, cfg_path, spec, 2500, "plain", disable_jit=True)
    compiled = _dump(tmp_path, cfg_path, spec, 2500, "compiled", disable_jit=False)
    assert plain.shape == compiled.shape == (3000, 25)
    assert np.abs(compiled[:, 1 + 12 * 0 + 5]).max() > 0.01          # the current moved: real work
    np.testing.assert_allclose(compiled, plain, rtol=1e-12, atol=1e-18)


def test_the_adaptive_states_are_the_same_compiled_and_plain(tmp_path, write_config):
    """The stiffness bias and the force state (both off by default) run the same in both modes."""
    cfg_path = write_config(SMALL_XY.replace("estimator: {kind: kalman}",
                                             "estimator: {kind: kalman, track_stiffness: true, track_force: true, force_step_sigma: 5, "
                                             "force_step_s: 0.05}"))
    spec = "circle:diameter=2mm,frequency=5Hz"
    plain = _dump(tmp_path, cfg_path, spec, 2500, "plain", disable_jit=True)
    compiled = _dump(tmp_path, cfg_path, spec, 2500, "compiled", disable_jit=False)
    assert np.abs(compiled[:, 1 + 12 * 0 + 5]).max() > 0.01
    np.testing.assert_allclose(compiled, plain, rtol=1e-12, atol=1e-18)


def _rows_and_faults(cfg, blocks: bool, ticks: int):
    ctl, _ = open_controller(cfg)
    for _ in range(ctl.settle_ticks):
        ctl.tick()
    ctl.enable()
    ctl.start_scan(parse_scan("circle:diameter=2mm,frequency=2Hz", list(cfg.axes)))
    done = 0
    while done < ticks and not ctl.faults:
        done += ctl.run_virtual(ticks - done) if blocks else (ctl.tick() or 1)
    return ctl.telemetry.last_rows(min(ctl.n, 9000)), ctl.faults, ctl.n


def test_a_block_inside_the_kernel_is_the_same_ticks_one_by_one(write_config):
    cfg = config.load(write_config(SMALL_XY))
    one, faults_one, n_one = _rows_and_faults(cfg, blocks=False, ticks=8000)
    block, faults_block, n_block = _rows_and_faults(cfg, blocks=True, ticks=8000)
    assert not faults_one and not faults_block
    assert n_one == n_block
    assert np.array_equal(one, block)


def test_a_fault_found_inside_a_block_is_latched_at_its_tick_with_its_words(write_config):
    """A following error the ramp-in of a fast circle cannot keep inside 10 nm: the block stops
    after the tick that found it, and the fault, its tick and its words are tick()'s."""
    text = SMALL_XY.replace("following_error_m: 0.0005", "following_error_m: 0.00000001")
    cfg = config.load(write_config(text))
    one, faults_one, n_one = _rows_and_faults(cfg, blocks=False, ticks=20000)
    block, faults_block, n_block = _rows_and_faults(cfg, blocks=True, ticks=20000)
    assert faults_one and faults_one[0].cause == FaultCause.FOLLOWING_ERROR
    assert [f.as_dict() for f in faults_block] == [f.as_dict() for f in faults_one]
    assert n_block == n_one
    assert np.array_equal(one, block)
    assert block[-1, 1 + 5] == 0.0 and block[-1, 1 + 11] == 0.0      # zero and disabled in that tick


def test_pid_equals_simple_pid_where_the_laws_agree():
    """simple-pid: P on the error, I clamped to the output limits, D on the measurement, no
    filter. vcmd's PID with an unfiltered derivative (beta = 1), no path rate and its integral
    clamp at the output limits is the same law; 2000 steps of a noisy measurement agree."""
    simple_pid = pytest.importorskip("simple_pid")
    dt, limit = 1e-4, 2.0
    ours = PID(10900.0, 270000.0, 126.0, dt, derivative_filter_hz=1e12, integral_limit=limit)
    theirs = simple_pid.PID(10900.0, 270000.0, 126.0, setpoint=0.0, sample_time=None,
                            output_limits=(-limit, limit))
    rng = np.random.default_rng(3)
    x = 0.0
    theirs(x, dt=dt)                           # its first call sets last_input; ours: reset(x)
    ours.reset(x)
    worst = 0.0
    for k in range(2000):
        x = 1e-5 * math.sin(k * 0.01) + 1e-7 * rng.standard_normal()
        setpoint = 2e-5 * math.sin(k * 0.003)
        theirs.setpoint = setpoint
        a = ours.update(setpoint, x, -limit, limit)
        b = theirs(x, dt=dt)
        worst = max(worst, abs(a - b))
    assert worst < 1e-12


def test_the_kernel_reports_faultcause_codes():
    for name in ("POSITION_LIMIT", "FOLLOWING_ERROR", "COMMAND_NAN", "READING_NAN", "READING_RANGE", "I2T",
                 "OVERSPEED", "FROZEN", "MODEL", "DAQ_TIMEOUT", "LINK_LOST", "FRAME_ERROR", "DRIVER_ERROR",
                 "FORCE_IMPLAUSIBLE", "AMP_SATURATED", "SUPPLY_LOST", "CURRENT_MISMATCH"):
        assert getattr(kt, name) == getattr(FaultCause, name).code, name
    assert len(FaultCause) < 32                # each has a latch slot in the axis block (LATCH)


@pytest.mark.parametrize("spec", ["circle:diameter=2mm,frequency=0.7Hz", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz",
                                  "triangle:amplitude=0.3mm,frequency=2Hz,phase=30deg",
                                  "square:amplitude=0.05mm,frequency=1Hz", "step:amplitude=0.5mm,at=0.2s",
                                  "zigzag:amplitude=1mm,fx=2Hz,fy=3Hz",
                                  "raster:width=2mm,height=1mm,lines=5,frequency=2Hz", "hold:position=1mm"])
def test_the_kernel_evaluates_every_shape_as_python_does(spec):
    """Each shape of the spec language is tagged for the kernel (vcmd.trajectory) and evaluated
    there with the same arithmetic: equal to the bit, ramp-in included, over 3 s."""
    from vcmd.kernel import layout as K
    from vcmd.kernel.trajectory import reference_at

    trajectories = parse_scan(spec, ["x", "y"]).start(0.1, {"x": 1e-4, "y": -2e-4})
    for name, traj in trajectories.items():
        params = traj.kernel_params()
        assert params is not None, f"{spec}: axis {name}'s shape is not compiled"
        ws = np.zeros(K.AXIS_BLOCK)
        ws[K.TR_KIND:K.TR_KIND + len(params)] = params
        for t in np.linspace(0.0, 3.1, 6201).tolist():
            assert reference_at(ws, 0, t) == traj.at(t), (spec, name, t)


def test_a_fault_injected_after_the_controller_is_made_still_acts_in_virtual_time(write_config):
    """Blocks of ticks run in the kernel only on the plain simulator; a fault injected into it
    later (a test's way in) turns them off, so the fault acts and is caught."""
    cfg = config.load(write_config(SMALL_XY))
    ctl, devices = open_controller(cfg)
    ctl.run_virtual(ctl.settle_ticks)
    ctl.enable()
    ctl.start_scan(parse_scan("circle:diameter=2mm,frequency=2Hz", list(cfg.axes)))
    devices["plant"].inject("nan_reading", "y", at_s=(ctl.n + 100) * 1e-4)
    ctl.run_virtual(2000)
    assert [(f.axis, f.cause) for f in ctl.faults] == [("y", FaultCause.READING_NAN)]
    assert ctl.faults[0].tick == ctl.n - 1
