"""The estimators' model of the amplifier inside a tick (vcmd.estimators.amplifier, issue 14).

Measured on the sim plant, whose current loop (a PI loop behind a reconstruction filter) is
not the estimator's model (a second-order response with no back-EMF): the correction must
remove most of the sampled model's L-di error, the stiffness filter must then stop learning
a stiffness error that is not there, and offline must give the live loop's estimate back.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
import yaml
from scipy.integrate import solve_ivp

from vcmd import config, recording
from vcmd.config import AmplifierConfig
from vcmd.errors import ConfigError
from vcmd.estimators import amplifier as amp_model
from vcmd.job import resolve_scan, run_job
from vcmd.offline import estimate

from .conftest import CONFIG, run_cli

BASE = yaml.safe_load((CONFIG / "sim-xy.yaml").read_text())
CIRCLE = "circle:diameter=2mm,frequency=0.15Hz"


def _config(*, amplifier: bool = True, noise: bool = False, estimator: dict | None = None):
    cfg = yaml.safe_load(yaml.safe_dump(BASE))
    dev = cfg["devices"]["plant"]
    if not noise:
        dev["adc"].update(bits=24, voltage_noise_v=0.0, current_noise_a=0.0)
        dev["vibration"] = {"force_rms_n": 0.0, "bandwidth_hz": 20.0}
    for axis in cfg["axes"].values():
        if not amplifier:
            axis.pop("amplifier", None)
        axis["estimator"].update(estimator or {})
    return config.loads(yaml.safe_dump(cfg))


def _record(cfg, tmp_path, seconds: float, name: str = "rec.csv", scan: str = CIRCLE):
    path = tmp_path / name
    result = run_job(cfg, resolve_scan(cfg, scan, seconds), record=str(path), virtual=True)
    assert result.faults == []
    return recording.read(path), result


def test_step_coefficients_are_the_exact_response():
    """One held step of i'' + 2 z w0 i' + w0^2 i = w0^2 u, against solve_ivp."""
    amp = AmplifierConfig(bandwidth_hz=1500.0, damping_ratio=0.7)
    dt = 1e-4
    c = amp_model.step_coefficients(amp, dt)
    w0 = 2 * math.pi * 1500.0
    for i0, d0, u in ((0.1, 0.0, 0.5), (-0.2, 300.0, 0.0), (0.0, -50.0, -1.0)):
        sol = solve_ivp(lambda t, s: [s[1], w0 * w0 * (u - s[0]) - 2 * 0.7 * w0 * s[1]], (0, dt), [i0, d0],
                        rtol=1e-12, atol=1e-14)
        i1, d1 = sol.y[:, -1]
        assert c[0] * i0 + c[1] * d0 + c[4] * u == pytest.approx(i1, abs=1e-10)
        assert c[2] * i0 + c[3] * d0 + c[5] * u == pytest.approx(d1, rel=1e-7, abs=1e-6)


def test_the_correction_removes_the_sampled_models_error(tmp_path):
    """With ideal converters, z - dx (the measurement's own error per tick) on the sim's closed
    loop: the trapezoid alone misses 12 % of L di at 10 kHz against a 2 kHz loop; with the
    model (which is not the sim's loop: no back-EMF, no integrator) what is left is over ten
    times smaller."""
    cfg = _config()
    rec, _ = _record(cfg, tmp_path, 2.0)
    est_axis = cfg.axes["x"]
    coil = est_axis.coil
    v, i, x, u = (rec.find(c, "x") for c in ("v", "i", "x", "u"))
    v, i = v - v[:400].mean(), i - i[:400].mean()
    dt = cfg.dt
    z0 = (0.5 * dt * (v[1:] + v[:-1]) - coil.inductance_h * np.diff(i)
          - coil.resistance_ohm * 0.5 * dt * (i[1:] + i[:-1])) / coil.force_constant_n_per_a
    est = amp_model_estimator(cfg)
    est.reset(v[0], i[0])
    corr = amp_model.corrections(est, amp_model.held_commands(u)[1:])
    z1 = z0 - corr / coil.force_constant_n_per_a
    keep = slice(3000, None)                         # enabled, past the blend-in's start
    err0 = np.std((z0 - np.diff(x))[keep])
    err1 = np.std((z1 - np.diff(x))[keep])
    assert err1 < err0 / 10, (err0, err1)


def amp_model_estimator(cfg):
    from vcmd.estimators import make_estimator
    return make_estimator(cfg.axes["x"], cfg.dt, 6e-4, 7.6e-5)


@pytest.mark.parametrize("modelled", [True, False])
def test_stiffness_filter_learns_no_stiffness_error_that_is_not_there(tmp_path, modelled):
    """The true plant is the model and the converters are ideal: what dk learns is the sampled
    model's own error. Without the amplifier model that is tens of N/m (the L-di error looks
    like a stiffness error on a slow scan); with it, under 1 N/m. (In the loop itself, without
    the model and with ideal converters, the model check trips on that error at 1 s.)"""
    rec, _ = _record(_config(), tmp_path, 6.0)
    # (the filter itself, learning on the slow circle: without the excitation gate, which holds
    # dk below a fifth of the resonance, tests/test_stiffness_gate.py)
    # (and learning from the start: on evidence, dk would not start on what it is asked to learn here)
    cfg = _config(amplifier=modelled, estimator={"track_stiffness": True, "stiffness_min_frequency_ratio": 0.0,
                                                 "stiffness_evidence_sigma2": 0.0})
    _, _, est = estimate(cfg, rec, "y", smooth=False)       # (causal: the live update, offline)
    if modelled:
        assert abs(est.dk) < 1.0, est.dk
    else:
        assert abs(est.dk) > 20.0, est.dk


def test_sensor_noise_does_not_bias_the_stiffness(tmp_path):
    """With the realistic converters of sim-xy (76 uA of current noise) the slew weight comes
    from the amplifier model's current step: from the measured one, the noise inside the weight
    biased dk by about -25 N/m in closed loop (docs/estimator.md)."""
    cfg = _config(noise=True, estimator={"track_stiffness": True, "stiffness_min_frequency_ratio": 0.0})
    rec, _ = _record(cfg, tmp_path, 10.0)
    _, _, est = estimate(cfg, rec, "y", smooth=False)
    assert abs(est.dk) < 6.0, est.dk


def test_offline_causal_is_the_live_estimate_with_the_model(tmp_path):
    cfg = _config(noise=True, estimator={"track_stiffness": True, "track_force": True})
    rec, _ = _record(cfg, tmp_path, 1.0, scan="lissajous:amplitude=0.5mm,fx=5Hz,fy=4Hz")
    _, x, _ = estimate(cfg, rec, "x", smooth=False)
    np.testing.assert_allclose(x, rec.find("xhat", "x"), rtol=0, atol=1e-11)


def test_a_recording_without_commands_is_estimated_without_the_model(tmp_path):
    cfg = _config(noise=True)
    rec, _ = _record(cfg, tmp_path, 0.5)
    keep = [k for k, name in enumerate(rec.columns) if not name.endswith(".u_A")]
    path = tmp_path / "no-u.csv"
    recording.write_columns(path, [rec.columns[k] for k in keep], [rec.data[:, k] for k in keep])
    _, x, est = estimate(cfg, recording.read(path), "x", smooth=False)
    assert not est.models_amplifier
    assert np.all(np.isfinite(x))


@pytest.mark.parametrize("text, words", [
    ("bandwidth_hz: 0.0", "bandwidth_hz"),
    ("bandwidth_hz: -2000.0", "bandwidth_hz"),
    ("{bandwidth_hz: 2000.0, damping_ratio: 0.0}", "damping_ratio"),
    ("{bandwidth_hz: 2000.0, damping_ratio: 50.0}", "damping_ratio"),
    ("{bandwidth_hz: 2000.0, ringing: 3}", "ringing"),
])
def test_bad_amplifier_keys_are_one_line_errors(text, words):
    cfg = yaml.safe_load(yaml.safe_dump(BASE))
    cfg["axes"]["x"]["amplifier"] = yaml.safe_load(text if text.startswith("{") else "{" + text + "}")
    with pytest.raises(ConfigError) as err:
        config.loads(yaml.safe_dump(cfg))
    assert words in str(err.value) and "\n" not in str(err.value)


def test_identify_electrical_writes_a_pasteable_amplifier_section(tmp_path):
    out = tmp_path / "el.yaml"
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--identify", "electrical", "--axis", "x", "-o", str(out))
    assert proc.returncode == 0, proc.stderr
    section = yaml.safe_load(out.read_text())["amplifier"]
    assert section["bandwidth_hz"] == pytest.approx(2000.0, rel=0.01)
    assert section["damping_ratio"] == pytest.approx(1.0, rel=0.02)
    cfg = yaml.safe_load(yaml.safe_dump(BASE))
    cfg["axes"]["x"]["amplifier"] = section
    assert config.loads(yaml.safe_dump(cfg)).axes["x"].amplifier == replace(
        AmplifierConfig(), bandwidth_hz=section["bandwidth_hz"], damping_ratio=section["damping_ratio"],
        supply_v=24.0)                                  # the config's supply, carried (not measured)
