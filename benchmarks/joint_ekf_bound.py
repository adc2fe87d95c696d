"""How well could a full-covariance filter learn the stiffness from this recording? A reference.

vcmd's kalman estimator tracks dR and dk with a scalar filter each, and shuts dk's gate on slow
scans (docs/estimator.md). Is the stiffness ±2 % target on the 0.15 Hz circle (<= 3 um RMS over
20 s, issue 14) out of its reach because of those choices, or because the recording holds too
little? This replays a recording's v and i through an extended Kalman filter built here, with
every bias a state of one full covariance and no gate:

    s = [x, x', x(n-1), e, dR, dk, c_th]
    x(n+1) = Phi [x, x'] + B [u(n-1), u(n)] - G dk x(n)        (dk: a force -dk x, G held over the tick)
    z(n)   = x(n) - x(n-1) + e h + (dR + c_th h_th(n)) c(n)     (the back-EMF integral, as in the kernel)

where ``h_th`` is i^2 through the coil's thermal lag (a leaky integral over ``--thermal-s``), so
``c_th h_th`` is a heating coil's R ripple at twice the scan's frequency, a modelled term rather
than an impostor of dk in quadrature with i. It prints the estimate error against the
simulator's true position for dk held, dk a state, and dk and c_th states, beside the live
estimate in the recording. Offline and slow (pure numpy, ~5 s per 20 s at 10 kHz): a research
reference, not an estimator to ship.

    vcmd run CONFIG --scan circle:diameter=2mm,frequency=0.15Hz --duration 20 --record rec.csv
    python benchmarks/joint_ekf_bound.py CONFIG rec.csv [--axis x]

Stop 29 (benchmarks/README.md): on sim-xy's stiffness +2 % circle it gives 3.9 um, and 1.2 um on
the base circle where the live estimator gives 0.22.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

import numpy as np
from scipy.linalg import expm

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "src"))

from vcmd import config, recording  # noqa: E402
from vcmd.controller import rest_window_ticks  # noqa: E402
from vcmd.errors import VcmdError  # noqa: E402
from vcmd.estimators import amplifier as amp  # noqa: E402
from vcmd.estimators import make_estimator  # noqa: E402
from vcmd.model import discretise_foh, stage_matrices  # noqa: E402
from vcmd.offline import sense_spec_for  # noqa: E402

#: the times dk is reported at [s after the enable]
DK_AT_S = (2.0, 5.0, 12.0)


def van_loan(a: np.ndarray, g: np.ndarray, q: float, dt: float) -> np.ndarray:
    """The discrete process noise of white noise of intensity ``q`` entering through ``g``."""
    n = a.shape[0]
    m = np.zeros((2 * n, 2 * n))
    m[:n, :n] = -a
    m[:n, n:] = g @ g.T * q
    m[n:, n:] = a.T
    e = expm(m * dt)
    return e[n:, n:].T @ e[:n, n:]


def replay_series(cfg: config.Config, rec: recording.Recording, axis: str) -> dict:
    """The enabled rows' v and i less the offsets the live loop zeroed at the enable (the mean
    over the rest window before it), the amplifier model's trapezoid corrections, and the truth."""
    t, dt, v, i = recording.coil_columns(rec, axis, cfg.axes)
    ax = rec.select_axis(axis)
    x = rec.find("x", ax)                                # (a recording of the sim driver has the truth)
    xhat = rec.find("xhat", ax)
    enabled = rec.find("enabled", ax)
    on = int(np.nonzero(enabled > 0.5)[0][0])
    spec = sense_spec_for(cfg, axis)
    est = make_estimator(cfg.axes[axis], dt, spec.voltage_noise_v, spec.current_noise_a)
    w = rest_window_ticks(cfg.axes[axis], cfg.loop.settle_s, dt)
    end = (on // w) * w
    v_off, i_off = v[end - w:end].mean(), i[end - w:end].mean()
    held = amp.held_commands(rec.find("u", ax)[on - 1:])
    corr = np.concatenate(([0.0], amp.corrections(est, held[1:])))
    return dict(t=t[on - 1:] - t[on - 1], dt=dt, v=v[on - 1:] - v_off, i=i[on - 1:] - i_off, corr=corr,
                x=x[on - 1:], xhat=xhat[on - 1:], spec=spec)


def joint_ekf(cfg: config.Config, axis: str, s: dict, track_k: bool, track_th: bool,
              thermal_s: float, dk_prior: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x, dk and c_th per row. The noise model is the live estimator's config: its disturbance
    force, R drift, offset drift, voltage model error and sense noise; dk's prior is
    ``stiffness_uncertainty`` (or ``dk_prior``) and its drift ``stiffness_drift_per_sqrt_s``; R's
    prior 5 %."""
    a_cfg = cfg.axes[axis]
    coil, stage, eopt = a_cfg.coil, a_cfg.stage, a_cfg.estimator
    alpha, ind, r0 = coil.force_constant_n_per_a, coil.inductance_h, coil.resistance_ohm
    k_model = stage.stiffness_n_per_m
    dt = s["dt"]
    a, b = stage_matrices(stage)
    phi, g0, g1 = discretise_foh(a, b, dt)
    aug = np.zeros((3, 3))
    aug[:2, :2] = a
    aug[:2, 2] = b[:, 0]
    g_held = expm(aug * dt)[:2, 2]                       # a force held over the tick
    n, i_r, i_k, i_t = 7, 4, 5, 6
    f = np.eye(n)
    f[:2, :2] = phi
    f[2, :] = 0.0
    f[2, 0] = 1.0
    f[:2, 2] = 0.0
    q_force = 2.0 * eopt.disturbance_force_n ** 2 / (2 * math.pi * eopt.disturbance_bandwidth_hz)
    q = np.zeros((n, n))
    q[:2, :2] = van_loan(a, b, q_force, dt) + np.outer(g0[:, 0], g0[:, 0]) * (alpha * s["spec"].current_noise_a) ** 2
    q[:2, :2] += np.diag([1e-30, 1e-24])
    q[3, 3] = (eopt.offset_drift_v_per_sqrt_s / alpha) ** 2 * dt
    q[i_r, i_r] = eopt.resistance_drift_ohm_per_sqrt_s ** 2 * dt
    q[i_k, i_k] = (eopt.stiffness_drift_per_sqrt_s * k_model) ** 2 * dt if track_k else 0.0
    vn = math.hypot(s["spec"].voltage_noise_v, eopt.voltage_model_error_v)
    inoise = s["spec"].current_noise_a
    r_meas = (0.5 * dt ** 2 * vn ** 2 + ((r0 * dt / 2 + ind) ** 2 + (r0 * dt / 2 - ind) ** 2) * inoise ** 2) / alpha ** 2
    p = np.zeros((n, n))
    p[:4, :4] = np.diag([1e-12, 1e-10, 1e-12, 1e-10])
    p[i_r, i_r] = (0.05 * r0) ** 2
    prior = eopt.stiffness_uncertainty if dk_prior is None else dk_prior
    p[i_k, i_k] = (prior * k_model) ** 2 if track_k else 0.0
    p[i_t, i_t] = 1.0 if track_th else 0.0               # [ohm / (A^2 s)]: sim-xy's 20 K/W coil is 0.2
    keep = math.exp(-dt / thermal_s)
    b_prev, b_now = (g0 - g1)[:, 0], g1[:, 0]
    v, i, corr = s["v"], s["i"], s["corr"]
    rows = len(v)
    xs, dks, ths = np.zeros(rows), np.zeros(rows), np.zeros(rows)
    st = np.zeros(n)
    h = np.zeros(n)
    h[0], h[2], h[3] = 1.0, -1.0, dt
    h_th = 0.0
    for k in range(1, rows):
        h_th = keep * h_th + (1.0 - keep) * thermal_s * 0.5 * (i[k] ** 2 + i[k - 1] ** 2)
        c = 0.5 * dt * (i[k] + i[k - 1]) / alpha
        z = (0.5 * dt * (v[k] + v[k - 1]) - ind * (i[k] - i[k - 1]) - corr[k]) / alpha - r0 * c
        x_last, dk = st[0], st[i_k]
        f[:2, 0] = phi[:, 0] - g_held * dk               # d/dx of -G dk x
        f[:2, i_k] = -g_held * x_last                    # d/d dk
        pred = f @ st
        pred[:2] = phi @ st[:2] - g_held * dk * x_last + b_prev * alpha * i[k - 1] + b_now * alpha * i[k]
        st = pred
        p = f @ p @ f.T + q                              # P- = F P F' + Q
        h[i_r] = c
        h[i_t] = c * h_th
        ph = p @ h
        gain = ph / (h @ ph + r_meas)                    # K = P- H' / (H P- H' + R)
        st = st + gain * (z - h @ st)                    # s = s- + K y
        p = p - np.outer(gain, ph)                       # P = (I - K H) P-
        xs[k], dks[k], ths[k] = st[0], st[i_k], st[i_t]
    return xs, dks, ths


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("config", type=Path, help="the config the recording was made with")
    ap.add_argument("recording", type=Path, help="a sim recording (vcmd run --record): it has the true x")
    ap.add_argument("--axis", default=None, help="the axis (default: the config's first)")
    ap.add_argument("--thermal-s", type=float, default=30.0,
                    help="the coil's thermal time constant for h_th [s] (default 30, sim-xy's heating case)")
    ap.add_argument("--stiffness-uncertainty", type=float, default=None, metavar="FRACTION",
                    help="dk's prior, 1 sigma relative (default: the config's estimator.stiffness_uncertainty)")
    args = ap.parse_args(argv)
    try:
        if not 0.1 <= args.thermal_s <= 3600:
            raise VcmdError(f"--thermal-s {args.thermal_s}: give 0.1 to 3600 s")
        if args.stiffness_uncertainty is not None and not 0.001 <= args.stiffness_uncertainty <= 0.5:
            raise VcmdError(f"--stiffness-uncertainty {args.stiffness_uncertainty}: give 0.001 to 0.5")
        cfg = config.load(args.config)
        axis = args.axis or next(iter(cfg.axes))
        if axis not in cfg.axes:
            raise VcmdError(f"--axis {axis!r}: the config has {', '.join(cfg.axes)}")
        s = replay_series(cfg, recording.read(args.recording), axis)
    except VcmdError as e:
        print(f"joint_ekf_bound.py: {e}", file=sys.stderr)
        return 1
    t = s["t"]
    late = t > 1.0

    def rms_um(err: np.ndarray, sel=slice(None)) -> float:
        return float(np.sqrt(np.mean(err[sel] ** 2)) * 1e6)

    def dk_at(dks: np.ndarray, at_s: float) -> str:
        return f"{dks[min(np.searchsorted(t, at_s), len(t) - 1)]:.1f}" if t[-1] >= at_s else ""

    print(f"{args.recording.name}, axis {axis}, {t[-1]:.1f} s after the enable; estimate error RMS [um] "
          f"against the true x; dk [N/m] (the model's k {cfg.axes[axis].stage.stiffness_n_per_m:g})")
    print("| filter | RMS | RMS after 1 s | " + " | ".join(f"dk at {a:g} s" for a in DK_AT_S)
          + " | dk at the end | c_th at the end [ohm/(A^2 s)] |")
    print("|---|---|---|" + "---|" * (len(DK_AT_S) + 2))
    live = s["xhat"] - s["x"]
    print(f"| the recording's own estimate | {rms_um(live):.2f} | {rms_um(live, late):.2f} |"
          + " |" * (len(DK_AT_S) + 2))
    for name, track_k, track_th in (("joint EKF, dk held", False, False), ("joint EKF, dk a state", True, False),
                                    ("joint EKF, dk and c_th states", True, True)):
        xs, dks, ths = joint_ekf(cfg, axis, s, track_k, track_th, args.thermal_s, args.stiffness_uncertainty)
        err = xs - s["x"]
        dk_cells = " | ".join(dk_at(dks, a) for a in DK_AT_S) if track_k else " | ".join("" for _ in DK_AT_S)
        print(f"| {name} | {rms_um(err):.2f} | {rms_um(err, late):.2f} | {dk_cells} | "
              f"{f'{dks[-1]:.1f}' if track_k else ''} | {f'{ths[-1]:.4f}' if track_th else ''} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
