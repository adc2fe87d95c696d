"""The estimators against references that do not share their code."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from vcmd.config import CoilConfig, EstimatorConfig, StageConfig
from vcmd.estimators import BackEmfEstimator, KalmanEstimator
from vcmd.estimators.kalman import reference_filter
from vcmd.hal.plant import AxisPlant, PlantParams

COIL = CoilConfig(resistance_ohm=9.1, inductance_h=0.0042, force_constant_n_per_a=8.81)
BIFLEX = StageConfig(stiffness_n_per_m=3688.0, damping_n_s_per_m=3.91, mass_kg=6.335)
DT = 1e-4


def recorded_run(n: int, resistance_scale: float = 1.0, noise: tuple = (6e-4, 7.6e-5), seed: int = 3,
                 amplitude_a: float = 0.3, frequency_hz: float = 1.0, stiffness_scale: float = 1.0):
    """(v, i, x_true) from the simulated plant driven by a sine current command."""
    plant = AxisPlant(PlantParams(COIL.resistance_ohm * resistance_scale, COIL.inductance_h,
                                  COIL.force_constant_n_per_a, BIFLEX.stiffness_n_per_m * stiffness_scale,
                                  BIFLEX.damping_n_s_per_m, BIFLEX.mass_kg), DT)
    rng = np.random.default_rng(seed)
    out = np.zeros((n, 3))
    for k in range(n):
        t = k * DT
        if k:
            plant.step(amplitude_a * math.sin(2 * math.pi * frequency_hz * t) * min(1.0, t / 0.5), 0.0)
        out[k] = (plant.v + noise[0] * rng.standard_normal(), plant.s[2] + noise[1] * rng.standard_normal(),
                  plant.s[0])
    return out


@pytest.mark.parametrize("track", [True, False])
def test_kalman_equals_filterpy_reference(track):
    """The hand-written hot path is the filterpy KalmanFilter, to rounding (constant dR).

    ``resistance_averaging_s = dt`` makes the dR filter take the innovations at their face
    value and ``resistance_update_s = dt`` updates it every tick, which is what the five-state
    filter does; the shipped defaults average longer and update every 10 ms.
    """
    est_cfg = EstimatorConfig(track_resistance=track, resistance_drift_ohm_per_sqrt_s=0.0,
                              resistance_averaging_s=DT, resistance_update_s=DT,
                              track_force=False)          # (the force-step detector is not filterpy's)
    data = recorded_run(6000, resistance_scale=1.02)
    fast = KalmanEstimator(COIL, BIFLEX, est_cfg, DT, 6e-4, 7.6e-5)
    kf, step = reference_filter(COIL, BIFLEX, est_cfg, DT, 6e-4, 7.6e-5)
    fast.update(*data[0, :2])
    kf.x[:] = 0.0
    kf.x[0, 0] = kf.x[2, 0] = fast.position
    worst = worst_innovation = 0.0
    for k in range(1, len(data)):
        v, i = data[k, :2]
        x_fast = fast.update(v, i)
        x_ref = step(kf, v, i, data[k - 1, 0], data[k - 1, 1])
        worst = max(worst, abs(x_fast - x_ref))
        # the innovation the model check sees is the full filter's, dR's part removed
        worst_innovation = max(worst_innovation, abs(fast.innovation - kf.y[0, 0]))
    assert worst < 1e-12                      # metres: equal to rounding
    assert worst_innovation < 1e-15           # of innovations about 5e-8 m
    if track:
        assert fast.resistance_ohm == pytest.approx(COIL.resistance_ohm + kf.x[5, 0], abs=1e-9)


def test_stiffness_sensitivity_carries_a_known_stiffness_error():
    """x = s + W dk: with the true plant 2 % stiffer than the model and dk set to that error
    (and held: a prior too narrow to move it), the estimate is as good as with the right
    model; without it, a 2 % scale error remains."""
    data = recorded_run(20000, stiffness_scale=1.02, amplitude_a=0.3, frequency_hz=0.5)
    dk = 0.02 * BIFLEX.stiffness_n_per_m
    errors = {}
    for track in (False, True):
        est = KalmanEstimator(COIL, BIFLEX, EstimatorConfig(track_stiffness=track, stiffness_uncertainty=1e-9),
                              DT, 6e-4, 7.6e-5)
        est.update(*data[0, :2])
        est.dk = dk if track else 0.0
        xs = np.array([est.update(*row[:2]) for row in data[1:]])
        errors[track] = np.abs(xs - data[1:, 2])[5000:].max()
        assert est.dk == pytest.approx(dk if track else 0.0, rel=1e-6)
    amplitude = np.abs(data[5000:, 2]).max()
    assert errors[False] > 0.015 * amplitude          # the 2 % scale error, uncorrected
    assert errors[True] < 0.1 * errors[False]         # carried by W


def test_kalman_with_random_walk_stays_close_to_reference():
    est_cfg = EstimatorConfig(resistance_averaging_s=DT, resistance_update_s=DT, track_force=False)
    data = recorded_run(6000, resistance_scale=1.02)
    fast = KalmanEstimator(COIL, BIFLEX, est_cfg, DT, 6e-4, 7.6e-5)
    kf, step = reference_filter(COIL, BIFLEX, est_cfg, DT, 6e-4, 7.6e-5)
    fast.update(*data[0, :2])
    kf.x[:] = 0.0
    kf.x[0, 0] = kf.x[2, 0] = fast.position
    diffs = [abs(fast.update(*data[k, :2]) - step(kf, *data[k, :2], *data[k - 1, :2])) for k in range(1, len(data))]
    # Friedland's split is exact only for a constant dR; with dR a random walk it is an
    # approximation that stays within a micrometre at worst and well under it on average
    assert max(diffs) < 1e-6
    assert np.sqrt(np.mean(np.square(diffs))) < 0.3e-6


def test_kalman_beats_backemf_with_resistance_error():
    """R 2 % off, open loop, with the shipped estimator (the force-step detector on): while dR
    converges it leaves innovations of one sign that a force step fits as well as R does. The
    detector took them for steps of -0.12 N (42 um RMS, for good) until it refused a step whose
    onset is the oldest innovation it keeps (docs/estimator.md, "track_force")."""
    data = recorded_run(30000, resistance_scale=1.02)
    kal = KalmanEstimator(COIL, BIFLEX, EstimatorConfig(), DT, 6e-4, 7.6e-5)
    bem = BackEmfEstimator(COIL, DT)
    xk = np.array([kal.update(v, i) for v, i, _ in data])
    xb = np.array([bem.update(v, i) for v, i, _ in data])
    late = slice(5000, None)
    err_k = np.sqrt(np.mean((xk[late] - data[late, 2]) ** 2))
    err_b = np.sqrt(np.mean((xb[late] - data[late, 2]) ** 2))
    assert err_k < 1e-6                       # under a micrometre with R 2 % off
    assert err_b > 100e-6                     # the paper's eq. 3 drifts by hundreds of micrometres
    assert kal.resistance_ohm == pytest.approx(9.1 * 1.02, rel=0.003)


def test_an_r_error_from_the_first_sample_is_not_taken_for_a_force_step():
    """Open loop, the biflex stage voltage-driven from rest at once (benchmarks/bench_accuracy.py's
    case (d)), R 2 % off, the shipped estimator. dR's guard in the force-step detector looked at
    how fast dR moves, and at the first samples dR has not moved yet: the R error's innovations
    passed for a 0.53 N step, kept for good (83 um RMS at 1 Hz, 290 at 5 Hz, from stop 22 on). At
    a reset dR is now presumed to be moving until it shows it is not: 0.057 um RMS."""
    from vcmd.validation import voltage_driven_recording
    lead, rate = 0.25, 1.0 / DT
    true_coil = replace(COIL, resistance_ohm=COIL.resistance_ohm * 1.02)
    s = 2j * math.pi
    g = COIL.force_constant_n_per_a / ((COIL.inductance_h * s + true_coil.resistance_ohm)
                                       * (BIFLEX.mass_kg * s * s + BIFLEX.damping_n_s_per_m * s + BIFLEX.stiffness_n_per_m)
                                       + COIL.force_constant_n_per_a ** 2 * s)
    ref = voltage_driven_recording(true_coil, BIFLEX, rate_hz=rate, duration_s=lead + 2.0,
                                   amplitude_v=1e-3 / abs(g), frequency_hz=1.0, delay_s=lead)
    rng = np.random.default_rng(1)
    v = ref.v + 6e-4 * rng.standard_normal(len(ref.v))
    i = ref.i + 7.6e-5 * rng.standard_normal(len(ref.i))
    est = KalmanEstimator(COIL, BIFLEX, EstimatorConfig(), DT, 6e-4, 7.6e-5)
    assert est.track_force                                    # (the default at 10 kHz)
    n0 = int(lead * rate)
    est.set_offsets(float(np.mean(v[:n0])), float(np.mean(i[:n0])))
    est.reset(v[n0 - 1], i[n0 - 1], x0=0.0)
    x = np.array([est.update(v[n], i[n]) for n in range(n0, len(v))])
    late = slice(int(0.5 * rate), None)
    assert est.force_n == 0.0                                 # no step kept
    assert np.sqrt(np.mean((x[late] - ref.x[n0:][late]) ** 2)) < 1e-6


def test_backemf_is_exact_with_ideal_converters():
    """Eq. 3, L term integrated exactly: on a smooth voltage drive (the paper's Simulink set-up,
    integrated independently by solve_ivp) it has no drift when R is right."""
    from vcmd.validation import voltage_driven_recording

    rec = voltage_driven_recording(COIL, BIFLEX, rate_hz=1.0 / DT, duration_s=2.0, amplitude_v=2.0,
                                   frequency_hz=1.0)
    bem = BackEmfEstimator(COIL, DT)
    x = np.array([bem.update(v, i) for v, i in zip(rec.v, rec.i)])
    assert np.max(np.abs(x - rec.x)) < 0.01e-6


def test_first_order_hold_removes_half_sample_lag():
    """A ZOH of the current would lag by half a sample; the FOH prediction does not."""
    from vcmd.model import discretise_foh, stage_matrices

    a, b = stage_matrices(BIFLEX)
    phi, g0, g1 = discretise_foh(a, b, DT)
    # drive the model with a ramp in force: FOH must reproduce the exact continuous response
    from scipy.linalg import expm
    ramp = 1.0  # N/s
    s = np.zeros(2)
    for k in range(100):
        s = phi @ s + g0[:, 0] * ramp * k * DT + g1[:, 0] * ramp * DT
    n = 4
    big = np.zeros((n, n))
    big[:2, :2] = a
    big[:2, 2] = b[:, 0]
    big[2, 3] = 1.0
    exact = expm(big * 100 * DT) @ np.array([0, 0, 0, ramp])
    assert np.allclose(s, exact[:2], rtol=1e-9, atol=1e-18)


def test_offsets_are_subtracted():
    est = KalmanEstimator(COIL, BIFLEX, EstimatorConfig(), DT, 6e-4, 7.6e-5)
    est.set_offsets(0.002, 5e-5)
    est.reset(0.002, 5e-5)
    for _ in range(2000):
        x = est.update(0.002, 5e-5)
    assert abs(x) < 1e-9


@pytest.mark.parametrize("kind", ["kalman", "backemf"])
def test_batch_form_equals_the_per_sample_form(kind):
    """`vcmd estimate`'s vectorised path gives the live loop's numbers, across chunk borders."""
    from vcmd.estimators import batch

    data = recorded_run(9000, resistance_scale=1.02)
    make = (lambda: KalmanEstimator(COIL, BIFLEX, EstimatorConfig(), DT, 6e-4, 7.6e-5)) if kind == "kalman" \
        else (lambda: BackEmfEstimator(COIL, DT))
    seq, vec = make(), make()
    for e in (seq, vec):
        e.set_offsets(1e-3, 2e-5)
        e.reset(*data[0, :2])
    x_seq = np.array([seq.update(v, i) for v, i, _ in data[1:]])
    old = batch.CHUNK
    batch.CHUNK = 1000                        # force several chunks
    try:
        x_vec = batch.run(vec, data[1:, 0], data[1:, 1])
    finally:
        batch.CHUNK = old
    np.testing.assert_allclose(x_vec, x_seq, rtol=0, atol=1e-12)
    assert vec.update(*data[-1, :2]) == pytest.approx(seq.update(*data[-1, :2]), abs=1e-12)


@pytest.mark.parametrize("rate_hz,amplifier,on", [(10000, False, True), (10000, True, True),
                                                  (5000, False, False), (2000, True, True), (1000, False, False)])
def test_the_force_step_detector_is_on_by_default_where_it_holds(rate_hz, amplifier, on):
    """estimator.track_force unset: on with the amplifier's response modelled or at 10 kHz and up
    (docs/estimator.md); an explicit true or false is taken as said."""
    from vcmd.config import AmplifierConfig

    amp = AmplifierConfig(bandwidth_hz=2000.0) if amplifier else None
    dt = 1.0 / rate_hz
    assert KalmanEstimator(COIL, BIFLEX, EstimatorConfig(), dt, 6e-4, 7.6e-5, amp).track_force is on
    for said in (True, False):
        assert KalmanEstimator(COIL, BIFLEX, EstimatorConfig(track_force=said), dt, 6e-4, 7.6e-5,
                               amp).track_force is said


def test_without_the_amplifier_modelled_a_brisk_scan_at_2_khz_holds():
    """sim-xy at 2 kHz without axes.<name>.amplifier, a 3/2 Hz Lissajous: with the force-step
    detector on it took the sampled model's L di error for steps, the estimate up to 315 um off
    and "external force implausible" at 5.7 s; off by default there, within a few um."""
    from vcmd import config
    from vcmd.job import resolve_scan, run_job

    from .conftest import SMALL_XY

    text = SMALL_XY.replace("rate_hz: 10000 ", "rate_hz: 2000 ", 1)
    text = "\n".join(line for line in text.splitlines()          # (the axes' models, not the sim's amplifier)
                     if not line.startswith("    amplifier: {bandwidth_hz: 2000.0, damping_ratio"))
    cfg = config.loads(text)
    assert all(a.amplifier.bandwidth_hz is None for a in cfg.axes.values())
    result = run_job(cfg, resolve_scan(cfg, "lissajous:amplitude=0.8mm,fx=3Hz,fy=2Hz", 6.0), virtual=True)
    assert result.faults == [], str(result.faults[0])
    for axis in ("x", "y"):
        assert result.summary["axes"][axis]["estimate_error_max_m"] < 10e-6, axis     # measured 3.6 / 2.7 um
