"""The offline observer's start from an unknown state and its smoother (issue 14), against
filterpy's KalmanFilter and rts_smoother, and on a recording that starts mid-motion."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import yaml
import pytest

from vcmd import config, recording
from vcmd.config import EstimatorConfig
from vcmd.estimators import KalmanEstimator, batch
from vcmd.estimators import smoother
from vcmd.estimators.kalman import reference_filter
from vcmd.offline import estimate

from .conftest import CONFIG, run_cli
from .test_estimators import BIFLEX, COIL, DT, recorded_run

#: the five-state filterpy filter is the two-stage one exactly for a constant dR counted at
#: face value every tick (tests/test_estimators.py says why)
EXACT = EstimatorConfig(resistance_drift_ohm_per_sqrt_s=0.0, resistance_averaging_s=DT, resistance_update_s=DT,
                        track_force=False)
NOISE = (6e-4, 7.6e-5)


def _moving(n: int = 2500, skip: int = 4000) -> np.ndarray:
    """(v, i, x) with the stage already swinging at the first sample, R 2 % off the model."""
    return recorded_run(skip + n, resistance_scale=1.02, frequency_hz=5.0)[skip:]


def _start(track: bool, big: bool):
    est = KalmanEstimator(COIL, BIFLEX, replace(EXACT, track_resistance=track), DT, *NOISE)
    if big:
        axis = replace(config.load(CONFIG / "sim-xy.yaml").axes["x"], estimator=est.config)
        P0 = smoother.unknown_start_covariance(est, axis, offsets_measured=False)
    else:
        # wide enough to be many decades above the steady state (the gain is time-varying
        # throughout), narrow enough that filterpy's rts_smoother can invert its priors
        wide = np.zeros(len(est.d.F))
        wide[:4] = [(20e-6) ** 2, (2e-3) ** 2, (20e-6) ** 2, (50e-6) ** 2]      # x, x', x_prev, e
        P0 = est.d.P_post + np.diag(wide)
    return est, P0


def _reference(est, s0, P0, data):
    """filterpy's filter (the observer's states and dR last) from the same start; its states and
    covariances."""
    n = len(s0)
    kf, step = reference_filter(COIL, BIFLEX, est.config, DT, *NOISE)
    kf.x[:] = 0.0
    kf.x[:n, 0] = s0
    kf.P[:n, :n] = P0
    xs, Ps = [kf.x.copy()], [kf.P.copy()]
    for k in range(1, len(data)):
        step(kf, data[k, 0], data[k, 1], data[k - 1, 0], data[k - 1, 1])
        xs.append(kf.x.copy())
        Ps.append(kf.P.copy())
    return kf, np.array(xs)[:, :, 0], np.array(Ps)


@pytest.mark.parametrize("track", [True, False])
@pytest.mark.parametrize("big", [True, False], ids=["unknown", "moderate"])
def test_start_from_an_unknown_state_is_filterpy_from_the_same_covariance(track, big):
    """To rounding. From the unknown state's covariance (the position known to 6 mm, the
    speed to 0.3 m/s) the first updates are ill-conditioned in any implementation, and the
    two agree to a part in 10^7 of that uncertainty (1 nm), then to 0.05 nm once the data
    pins the state."""
    data = _moving()
    est, P0 = _start(track, big=big)
    est.reset(*data[0, :2])
    s0 = np.array(est.s)
    st = smoother.startup(est, P0, len(data) - 1)
    assert st.M == len(data) - 1                # time-varying all through (it takes seconds)
    x = smoother.forward_start(est, data[:, 0], data[:, 1], st)
    _, ref, _ = _reference(est, s0, P0, data)
    np.testing.assert_allclose(x, ref[1:, 0], rtol=0, atol=1e-9 if big else 1e-13)
    np.testing.assert_allclose(x[200:], ref[201:, 0], rtol=0, atol=5e-11 if big else 1e-13)
    if track:
        assert est.resistance_ohm == pytest.approx(COIL.resistance_ohm + ref[-1, -1], abs=1e-9)
    # a quarter of a second pins what the first sample knew to millimetres
    assert abs(x[0] - data[1, 2]) > 100e-6 if big else 10e-6
    assert abs(x[-1] - data[-1, 2]) < (5e-6 if track else 200e-6)     # (R is 2 % off)


def test_the_start_hands_over_to_the_steady_state_gain():
    """Once converged, the steady-state batch path continues from where the start left it."""
    est, P0 = _start(True, big=False)
    P0[3, 3] = est.d.P_post[3, 3]              # the offset known: converges in a few seconds
    data = recorded_run(60000, resistance_scale=1.02)
    est.reset(*data[0, :2])
    st = smoother.startup(est, P0, len(data) - 1)
    assert 0 < st.M < len(data) - 1
    assert np.allclose(st.K[-1], est.d.K[:, 0], rtol=smoother.CONVERGED, atol=0)
    x = smoother.forward_start(est, data[:, 0], data[:, 1], st)
    rest = batch.run(est, data[st.M + 1:, 0], data[st.M + 1:, 1])
    assert len(x) == st.M and np.all(np.isfinite(rest))
    assert abs(rest[-1] - data[-1, 2]) < 1e-6


def _smoothed_reference(kf, xs, Ps, data):
    """filterpy's rts_smoother on filterpy's filter.

    Two changes of variables, both exact in exact arithmetic, make it usable here:
    rts_smoother leaves out the control input, so it smooths the states less their
    deterministic response to the current (linearity); and it inverts the a-priori
    covariance, in which x and x_prev are correlated to 1 - 1e-10 (their difference is what
    the back-EMF measures, to picometres), so it works on [x, x', x - x_prev, e, ..., dR], each
    scaled by its own spread. A state with no variance (dR when it is not tracked) is left out.
    """
    keep = np.nonzero(np.diag(Ps[-1]) > 0)[0]
    n = len(keep)
    F, B, Q = kf.F[np.ix_(keep, keep)], kf.B[keep], kf.Q[np.ix_(keep, keep)]
    xs = xs[:, keep]
    Ps = np.array([P[np.ix_(keep, keep)] for P in Ps])
    det = np.zeros((len(data), n))
    for k in range(1, len(data)):
        u = np.array([COIL.force_constant_n_per_a * data[k - 1, 1], COIL.force_constant_n_per_a * data[k, 1]])
        det[k] = F @ det[k - 1] + B @ u
    T = np.eye(n)
    T[2, 0] = 1.0                              # x - x_prev
    T[2, 2] = -1.0
    spread = np.sqrt(np.diag(T @ Ps[-1][:n, :n] @ T.T))
    G = np.diag(1.0 / spread) @ T              # the new variables are G x
    Gi = np.linalg.inv(G)
    Xg = (xs - det) @ G.T
    Pg = np.array([G @ P @ G.T for P in Ps])
    Fg, Qg = G @ F @ Gi, G @ Q @ G.T
    sm, _, _, _ = kf.rts_smoother(Xg[:, :, None], Pg, [Fg] * len(data), [Qg] * len(data))
    return sm[:, :, 0] @ Gi.T + det


@pytest.mark.parametrize("track", [True, False])
@pytest.mark.parametrize("big", [True, False], ids=["time-varying", "steady"])
def test_smoother_is_filterpy_rts(track, big):
    """Both parts of the smoother: through the start's time-varying stretch, and (from the
    steady-state covariance, so filterpy's gain is the steady one too) the LTI part."""
    data = _moving(1500)
    est, P0 = _start(track, big=False)
    if not big:
        P0 = est.d.P_post.copy()
    est.reset(*data[0, :2])
    s0 = np.array(est.s)
    st = smoother.startup(est, P0, len(data) - 1)
    assert (st.M == len(data) - 1) if big else st.M == 0
    blocks = []
    smoother.forward_start(est, data[:, 0], data[:, 1], st, blocks)
    batch.run(est, data[st.M + 1:, 0], data[st.M + 1:, 1], blocks=blocks, offset=st.M + 1)
    old = batch.CHUNK
    batch.CHUNK = 400                           # several chunks, so the checkpoints are used
    try:
        x = smoother.smooth(est, data[:, 0], data[:, 1], s0, st, blocks)
    finally:
        batch.CHUNK = old
    kf, xs, Ps = _reference(est, s0, P0, data)
    ref = _smoothed_reference(kf, xs, Ps, data)        # its last column is dR when tracked
    # through the start with dR tracked, filterpy's own rounding shows: its smoothed dR, which for
    # a constant dR is the last filtered one at every sample, is off that by 4e-7 of itself
    np.testing.assert_allclose(x, ref[:, 0], rtol=0, atol=5e-10 if (big and track) else 2e-11)
    if track:
        assert ref[-1, -1] == pytest.approx(est.dr, rel=1e-8)
    # smoothing is not filtering: the two differ by far more than that
    assert np.max(np.abs(ref[:, 0] - xs[:, 0])) > 1e-8


def _cut_recording(tmp_path, cfg_name: str, scan: str, duration: float, cut_s: float):
    full = tmp_path / "full.csv"
    proc = run_cli("run", str(CONFIG / cfg_name), "--scan", scan, "--duration", str(duration), "--record", str(full))
    assert proc.returncode == 0, proc.stderr
    rec = recording.read(full)
    keep = rec.data[:, 0] >= cut_s
    cut = tmp_path / "cut.csv"
    recording.write_columns(cut, rec.columns, [rec.data[keep, j] for j in range(len(rec.columns))])
    return recording.read(cut)


def test_a_recording_that_starts_mid_motion_converges_within_half_a_second(tmp_path):
    """Biflex, 1 mm circle at 1 Hz, the recording cut 1.5 s into the run: the stage moves at
    3 mm/s at the first row. After 0.5 s the start is forgotten: the error is what the
    steady-state observer's own covariance says its error is (2 sigma RMS), where the live
    loop's start (a guess, the steady-state gain) is still off by tens of micrometres."""
    cfg = config.load(CONFIG / "sim-xy.yaml")
    rec = _cut_recording(tmp_path, "sim-xy.yaml", "circle:diameter=1mm,frequency=1Hz", 2.5, 1.5)
    truth = rec.find("x", "x")
    assert abs(np.diff(truth[:2])[0]) / DT > 1e-3             # moving at the first row
    results = {}
    for name, kw in (("guess", dict(smooth=False, start="rest")), ("forward", dict(smooth=False)),
                     ("smoothed", {})):
        t, x, est = estimate(cfg, rec, "x", **kw)
        late = t - t[0] >= 0.5
        results[name] = math.sqrt(float(np.mean((x[late] - truth[late]) ** 2)))
    sigma = math.sqrt(est.d.P_post[0, 0])                      # the steady state's 1-sigma position error
    assert results["forward"] < 2 * sigma and results["smoothed"] < 2 * sigma, (results, sigma)
    # (with the amplifier modelled both are at the noise floor, 0.11-0.12 um: the smoother is no
    # worse, within 10 %; without the model it won by 0.26 against 0.21 um)
    assert results["smoothed"] <= 1.1 * results["forward"], results
    assert results["guess"] > 10 * results["forward"], results
    assert results["forward"] < 2e-6                           # the bound on the biflex stage


@pytest.mark.parametrize("adaptive", ["track_force: true", "track_stiffness: true, track_force: true"])
def test_an_observer_with_adaptive_states_starts_mid_motion_as_the_linear_one_does(adaptive, tmp_path):
    """The same cut recording with the force-step detector (and the stiffness) on: the adaptive
    observer starts from the unknown state as the linear one does, its adaptive states at their
    priors through the start-up, and the amplifier model brought along. From the live loop's
    guess it was 74 um RMS off after 0.5 s (the guessed start's error read as a force step);
    now it is the linear observer's causal figure (smoothed, with the force state alone)."""
    text = (CONFIG / "sim-xy.yaml").read_text()
    linear_cfg = config.loads(text.replace("estimator: {kind: kalman}",
                                           "estimator: {kind: kalman, track_force: false}"))
    cfg = config.loads(text.replace("estimator: {kind: kalman}", "estimator: {kind: kalman, " + adaptive + "}"))
    rec = _cut_recording(tmp_path, "sim-xy.yaml", "circle:diameter=1mm,frequency=1Hz", 2.5, 1.5)
    truth = rec.find("x", "x")
    t, x_lin, _ = estimate(linear_cfg, rec, "x", smooth=False)
    t, x, _ = estimate(cfg, rec, "x")                          # (the default asks for smoothing)
    late = t - t[0] >= 0.5
    rms = math.sqrt(float(np.mean((x[late] - truth[late]) ** 2)))
    rms_lin = math.sqrt(float(np.mean((x_lin[late] - truth[late]) ** 2)))
    assert rms < 2e-6 and rms < 1.5 * rms_lin, (rms, rms_lin)


def test_a_cable_pull_the_causal_pass_found_is_a_known_input_to_the_smoother(tmp_path):
    """A 0.2 N pull on x held 1.5 s on the slow circle: the live loop's force-step detector
    finds it (about 8 um off at its edges, then within 1 um); offline, a causal pass finds the
    same steps and the smoother runs the linear observer with them as known inputs: within
    1 um all through (0.42 um RMS against the causal 0.79, measured). Smoothed without them it is
    tens of um off for as long as the pull lasts: the force hides from a linear observer."""
    text = (CONFIG / "sim-xy.yaml").read_text().replace(
        "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n",
        "    vibration: {force_rms_n: 0.0005, bandwidth_hz: 20.0}\n    faults:\n"
        "      - {kind: disturbance, channel: x, at_s: 2.0, duration_s: 1.5, force_n: 0.2}\n")
    assert "faults:" in text
    with_force = text.replace("estimator: {kind: kalman}", "estimator: {kind: kalman, track_force: true}")
    (tmp_path / "pull.yaml").write_text(with_force)
    proc = run_cli("run", str(tmp_path / "pull.yaml"), "--scan", "circle:diameter=2mm,frequency=0.15Hz",
                   "--duration", "4.5", "--record", str(tmp_path / "pull.csv"))
    assert proc.returncode == 0, proc.stderr
    rec = recording.read(tmp_path / "pull.csv")
    truth = rec.find("x", "x")
    err = {}
    for name, text_, kw in (("causal", with_force, dict(smooth=False)), ("smoothed", with_force, {}),
                            ("linear", text.replace("estimator: {kind: kalman}",
                                                    "estimator: {kind: kalman, track_force: false}"), {})):
        _, x, _ = estimate(config.loads(text_), rec, "x", **kw)
        err[name] = (math.sqrt(float(np.mean((x - truth) ** 2))), float(np.max(np.abs(x - truth))))
    np.testing.assert_allclose(estimate(config.loads(with_force), rec, "x", smooth=False, start="rest")[1],
                               rec.find("xhat", "x"), rtol=0, atol=1e-11)    # the causal pass is the live loop's
    assert err["smoothed"][1] < 2e-6 and err["smoothed"][0] < 0.7 * err["causal"][0], err
    assert err["causal"][1] > 4e-6, err                        # (the live loop's edges)
    assert err["linear"][1] > 30e-6, err


def test_estimate_smooths_by_default_and_causal_is_the_live_loop(tmp_path):
    """On a vcmd run recording: --causal gives back the live xhat; the default is the smoothed
    estimate, closer to the truth on the biflex stage (docs/estimator.md, "Offline")."""
    full = tmp_path / "rec.csv"
    proc = run_cli("run", str(CONFIG / "sim-xy.yaml"), "--scan", "circle:diameter=1mm,frequency=1Hz",
                   "--duration", "2", "--record", str(full))
    assert proc.returncode == 0, proc.stderr
    live = recording.read(full)
    outs = {}
    for flag in ((), ("--causal",)):
        out = tmp_path / f"x{len(flag)}.csv"
        proc = run_cli("estimate", str(CONFIG / "sim-xy.yaml"), str(full), "--axis", "x", "-o", str(out), *flag)
        assert proc.returncode == 0, proc.stderr
        outs[flag] = recording.read(out).data[:, 1]
    np.testing.assert_allclose(outs[("--causal",)], live.find("xhat", "x"), rtol=0, atol=1e-11)
    truth = live.find("x", "x")
    err = {k: float(np.sqrt(np.mean((v - truth) ** 2))) for k, v in outs.items()}
    assert err[()] < 0.9 * err[("--causal",)], err


def test_the_smoother_takes_the_stiffness_error_the_causal_pass_learned_as_known(tmp_path):
    """A stage 2 % stiffer than its model, on the 5/4 Hz Lissajous, track_stiffness on (dk learns
    there). Offline the
    causal pass ends with dk learned from the whole recording, and the linear observer is
    smoothed with its force -dk x as a known input from the first row: 0.30 um RMS on y against
    the causal pass's 0.57 (measured; the causal pass spends its first second learning dk), and
    26 um with dk held, the 2 % scale error itself."""
    data = yaml.safe_load((CONFIG / "sim-xy.yaml").read_text())
    data["devices"]["plant"]["channels"] = {ch: {"stage": {"stiffness_n_per_m": 3688.0 * 1.02}} for ch in "xy"}
    for axis in data["axes"].values():
        # (dk learning from the start: the smoother's use of it is the point, not when it starts)
        axis["estimator"] = {**axis["estimator"], "track_stiffness": True, "stiffness_evidence_sigma2": 0.0}
    cfg_path = tmp_path / "stiff.yaml"
    cfg_path.write_text(yaml.safe_dump(data))
    proc = run_cli("run", str(cfg_path), "--scan", "lissajous:amplitude=1mm,fx=5Hz,fy=4Hz", "--duration", "4",
                   "--record", str(tmp_path / "rec.csv"))
    assert proc.returncode == 0, proc.stderr
    rec = recording.read(tmp_path / "rec.csv")
    truth = rec.find("x", "y")
    cfg = config.loads(cfg_path.read_text())
    err = {}
    for name, kw in (("causal", dict(smooth=False)), ("smoothed", {})):
        _, x, est = estimate(cfg, rec, "y", **kw)
        err[name] = math.sqrt(float(np.mean((x - truth) ** 2)))
        if name == "causal":
            assert est.dk == pytest.approx(0.02 * 3688.0, rel=0.25), est.dk     # learned from the recording
    assert err["smoothed"] < 0.7 * err["causal"] and err["smoothed"] < 0.5e-6, err
