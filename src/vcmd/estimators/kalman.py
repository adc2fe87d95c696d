"""``kalman``: the flexure-model observer, with coil-resistance tracking.

Why it beats the paper's eq. 3: below resonance the back-EMF is tiny next to
the R i drop, so a pure integrator drifts with every error in R and every
converter offset. The spring rescues it: the model ``m x'' + c x' + k x =
alpha i`` knows where the stage must be from the current alone at low
frequency, and the back-EMF says how it moves at high frequency. The Kalman
gain blends the two by their noise.

State (filterpy names)::

    s = [x, x', x_prev, e]     position, velocity, last position, velocity-equivalent offset

Prediction, first-order hold of the measured current (no half-sample lag)::

    [x, x'](n) = Phi [x, x'](n-1) + G0 u(n-1) + G1 (u(n) - u(n-1)),   u = alpha i
    x_prev(n)  = x(n-1);   e(n) = e(n-1)

Measurement, the paper's eq. 3 over one sample, with the L term integrated
exactly (never differentiate the current)::

    z(n) = [dt/2 (v(n) + v(n-1)) - R0 dt/2 (i(n) + i(n-1)) - L (i(n) - i(n-1)) - a(n)] / alpha
         = x(n) - x_prev(n) + e dt + dR * c(n) + noise,    c(n) = dt/2 (i(n) + i(n-1)) / alpha

where ``a(n)`` is what the trapezoid makes of the current amplifier's slew inside the tick, from
a model of the amplifier run on the commands (:mod:`.amplifier`; 0 without one).

``dR = R - R0`` (the coil heats) enters through a measurement coefficient
that changes every tick with the current, so it is estimated by Friedland's
two-stage filter: a bias-free filter at its steady-state gain (constant, so
cheap), a sensitivity vector ``V`` of that filter to dR, and a scalar filter
for dR itself. For a constant dR this equals the full five-state Kalman
filter exactly (Ignagni 1981); ``reference_filter()`` builds that filter
with filterpy and the tests hold the two together.

What it assumes: no unmodelled constant force (gravity on a vertical axis, a
cable preload) - that is indistinguishable from a current offset - and
position zero at rest with zero current. Errors in alpha or k show as scale
errors in x. See docs/estimator.md.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from scipy.linalg import solve_discrete_are

from ..config import AmplifierConfig, CoilConfig, EstimatorConfig, StageConfig
from ..kernel import layout as L
from ..kernel.estimator import KIND_KALMAN, kalman_reset, kalman_update, kalman_update_resistance
from ..model import discretise_foh, discretise_noise, stage_matrices
from ..kernel.views import KernelState, counter, flag, scalar, vector
from . import amplifier as amplifier_model


@dataclass(frozen=True)
class KalmanDesign:
    """Every matrix of the observer, in filterpy's names."""

    dt: float
    F: np.ndarray          # 5x5 transition
    B: np.ndarray          # 5x2 input, for the control vector [u(n-1), u(n)]
    H: np.ndarray          # 1x5 measurement of the bias-free filter
    Q: np.ndarray          # 5x5 process noise
    R: np.ndarray          # 1x1 measurement noise
    P_prior: np.ndarray    # steady-state a-priori covariance
    P_post: np.ndarray     # steady-state a-posteriori covariance
    K: np.ndarray          # 5x1 steady-state gain
    q_resistance: float    # random-walk variance of dR per tick [ohm^2]
    p_resistance0: float   # initial variance of dR [ohm^2]
    innovation_var: float  # H P_prior H' + R
    resistance_innovation_var: float  # what the dR filter takes one innovation's variance to be
    q_stiffness: float = 0.0   # random-walk variance of dk per tick [(N/m)^2]
    p_stiffness0: float = 0.0  # initial variance of dk [(N/m)^2]
    stiffness_innovation_var: float = 1.0  # what the dk filter takes one innovation's variance to be


def design(coil: CoilConfig, stage: StageConfig, est: EstimatorConfig, dt: float,
           voltage_noise_v: float, current_noise_a: float) -> KalmanDesign:
    """Tune the observer from the converter noise and the configured disturbance."""
    alpha, L, R0 = coil.force_constant_n_per_a, coil.inductance_h, coil.resistance_ohm
    a, b = stage_matrices(stage)
    phi, g0, g1 = discretise_foh(a, b, dt)

    F = np.zeros((5, 5))
    F[:2, :2] = phi
    F[2, 0] = 1.0                               # x_prev(n) = x(n-1)
    F[3, 3] = 1.0                               # e is a random walk
    B = np.zeros((5, 2))
    B[:2, 0] = (g0 - g1)[:, 0]                  # G0 u(n-1) + G1 (u(n) - u(n-1))
    B[:2, 1] = g1[:, 0]
    H = np.array([[1.0, 0.0, -1.0, dt, 0.0]])      # z = x - x_prev + e dt
    F[:2, 4] = g0[:, 0]                         # a force held over the step moves [x, x'] as u does

    # process noise: the unmodelled force as white noise of the same low-frequency PSD, plus
    # the current-sensor noise, which enters through the input u = alpha i.
    omega_b = 2.0 * math.pi * est.disturbance_bandwidth_hz
    q_force = 2.0 * est.disturbance_force_n ** 2 / omega_b       # N^2 / Hz
    Q = np.zeros((5, 5))
    Q[:2, :2] = discretise_noise(a, b, q_force, dt)
    sigma_u = alpha * current_noise_a
    Q[:2, :2] += B[:2] @ B[:2].T * sigma_u ** 2
    offset_rate = est.offset_drift_v_per_sqrt_s / alpha          # (m/s) / sqrt(s)
    Q[3, 3] = offset_rate ** 2 * dt
    # a floor keeps the Riccati equation well posed with ideal converters
    Q[:2, :2] += np.diag([1e-30, 1e-24])
    if est.track_force:
        # f: the external force found so far, held over each step (it moves [x, x'] as u
        # does) and for ever. It has no gain of its own: a steady force cannot be seen in the
        # back-EMF once the spring has taken it up (x and f move together along a direction
        # z does not see). f changes only when a detected step is folded in
        # (vcmd.kernel.estimator._force_step).
        F[4, 4] = 1.0

    # measurement noise of z: the voltage enters with dt/2 on two samples, the current with
    # (R0 dt/2 +- L) on two samples. The voltage noise includes what the sampled model misses
    # (the trapezoid across the amplifier's transients between samples), as an equivalent noise.
    voltage_noise_v = math.hypot(voltage_noise_v, est.voltage_model_error_v)
    var_z = (0.5 * dt ** 2 * voltage_noise_v ** 2
             + ((R0 * dt / 2 + L) ** 2 + (R0 * dt / 2 - L) ** 2) * current_noise_a ** 2) / alpha ** 2
    Rm = np.array([[max(var_z, 1e-26)]])

    n = 4                                       # f has no gain: without a step it stays as it is
    P_prior = np.zeros((5, 5))
    P_prior[:n, :n] = solve_discrete_are(F[:n, :n].T, H[:, :n].T, Q[:n, :n], Rm)
    S = (H @ P_prior @ H.T).item() + Rm.item()
    K = P_prior @ H.T / S
    P_post = (np.eye(5) - K @ H) @ P_prior

    q_r = est.resistance_drift_ohm_per_sqrt_s ** 2 * dt if est.track_resistance else 0.0
    p_r0 = (0.02 * R0) ** 2 if est.track_resistance else 0.0   # commissioned R: within 2 %
    k0 = stage.stiffness_n_per_m
    q_k = (est.stiffness_drift_per_sqrt_s * k0) ** 2 * dt if est.track_stiffness else 0.0
    p_k0 = (est.stiffness_uncertainty * k0) ** 2 if est.track_stiffness else 0.0
    # The dR filter sees the bias-free innovations, whose errors are not white: what is left of
    # the electrical model (the trapezoid on v during fast current changes, L's own error) is
    # correlated over many ticks. Counting one averaging window as one independent measurement
    # keeps dR from chasing those errors, which would feed straight back into x through V. It
    # also keeps dR from explaining a fault away: with the amplifier modelled the innovations
    # are nearly white, and at face value (a window of one tick) dR tracks a 3 % warm coil
    # better (0.23 / 0.75 um against 0.50 / 3.7), but takes up a stuck stage, a shorted coil or
    # an offset step as a change of R for 350-370 ticks, past their 300-tick budget
    # (docs/estimator.md).
    window = max(1.0, est.resistance_averaging_s / dt)
    return KalmanDesign(dt=dt, F=F, B=B, H=H, Q=Q, R=Rm, P_prior=P_prior, P_post=P_post, K=K,
                        q_resistance=q_r, p_resistance0=p_r0, innovation_var=S,
                        resistance_innovation_var=S * window, q_stiffness=q_k, p_stiffness0=p_k0,
                        stiffness_innovation_var=S * max(1.0, est.stiffness_averaging_s / dt))


#: the time constant through which x takes a found force step as it is measured [s]
STEP_BLEND_S = 0.01
#: the slowest loop at which the force-step detector holds without the amplifier modelled: at 5 kHz
#: and below the sampled model misses enough of L di on a brisk scan that the detector takes it
#: for steps and folds them in (sim-xy without axes.<name>.amplifier, a 3/2 Hz Lissajous or a
#: raster: 60-570 um off, no fault or a late one; at 10 kHz 0.8-1.7 um, as with the model)
FORCE_STEPS_UNMODELLED_MIN_RATE_HZ = 10_000


def track_force_by_default(amplifier: AmplifierConfig | None, dt: float) -> bool:
    """What ``estimator.track_force`` left unset (null) means: on with the amplifier's response
    modelled (``axes.<name>.amplifier.bandwidth_hz``), or at 10 kHz and up."""
    modelled = amplifier is not None and amplifier.bandwidth_hz is not None
    return modelled or round(1.0 / dt) >= FORCE_STEPS_UNMODELLED_MIN_RATE_HZ


def track_stiffness_by_default(amplifier: AmplifierConfig | None) -> bool:
    """What ``estimator.track_stiffness`` left unset (null) means: on with the amplifier's response
    modelled. Without the model the sampled L di error reads as a stiffness error on a brisk scan
    (57 um of estimate error at worst at 2 kHz, against 3.6: stop 26). On since stop 29, when dk
    began to start only on evidence: on a stage that is its model it never starts, and the
    estimate is dk held's to the bit (docs/estimator.md)."""
    return amplifier is not None and amplifier.bandwidth_hz is not None


#: how fast dR moves is a mean of |its change| per second forgotten over this long [s]
RATE_FORGET_S = 0.1
#: the force-step detector raises no alarm while dR moves faster than this share of R per second
#: (a coil warmer than R0 at a start: 3 % converges in about a second; a 20 K/W coil warms at
#: 0.2 %/s at most). 1 %/s left the warm-coil Lissajous 28.6 um off, 0.4 %/s 14.6; every fault
#: budget, the pulls and the recording hashes are the same at either
DR_RATE_MAX_PER_S = 0.004
#: at a reset dR is presumed to move for this long [s], and the force-step detector is held until
#: the first block end after it (30 ms at the default 10 ms blocks): dR's first blocks then show
#: whether it moves. 70 ms (stop 26) also hid a cable pull that began within 70 ms of the loop's
#: enable (a reset: 100 um, silent; benchmarks/pull_onsets.py); an R 2 % off from the first
#: sample is kept out at 20 ms and up (tests/test_estimators.py)
DR_PRESUMED_S = 0.025

#: the time constant through which x takes the stiffness error as its filter updates it [s]
STIFFNESS_BLEND_S = 0.05
#: dk starts to learn on evidence (``estimator.stiffness_evidence_sigma2``): the fit of a stiffness
#: error to the innovations, forgotten over this long [s]. On a stage that is its model dk then
#: never starts, and a cable pull meeting dk's first learning (which took up part of its transient
#: and hid it: 3 of 33 onsets on the 5/4 Hz Lissajous) cannot happen (benchmarks/README.md, stop 29)
STIFFNESS_EVIDENCE_S = 0.25
#: evidence past this [sigma^2] is warm: a step found then, while dk does not learn yet, may be the
#: stiffness error's first innovations, and is dropped if dk starts while it is measured. A cold
#: one stands: a stuck stage's step comes before its evidence (0.05 sigma^2), and dropping it
#: took the stuck stage on the 1 Hz circle 1457 ticks and 293 um to latch, against 916 and 95
STIFFNESS_WARM_SIGMA2 = 10.0
#: a warm step's fold waits at most this long for the evidence to cool or to start dk [s]
STEP_WAIT_S = 0.3
#: a dropped step is measured on for this long while x lets go of it through its lag [s]
STEP_LET_GO_S = 0.05
#: the force-step detector raises no alarm while dk moves faster than this share of k per second:
#: as dk settles after its start, the stiffness error left shows as innovations of one sign
#: (sim-bench's y on the 5/4 Hz Lissajous folded a -0.095 N step at 57 sigma^2, 30 um RMS)
DK_RATE_MAX_PER_S = 0.01
#: dk on its bound (``estimator.stiffness_bound``) for this long is a fault, "model inconsistent":
#: the stage is further from its model than dk may take up, and the estimate off by the rest, with
#: nothing else to say so (a payload of 10 % on the 5/4 Hz Lissajous, 400-625 N/m of apparent
#: stiffness against the bound's 369: 54 um RMS, silent) [s]
DK_PINNED_S = 0.3
#: the stiffness filter's excitation gate judges the scan's frequency over this long [s]
EXCITATION_S = 1.0
#: and takes the stage's excursion as at least this share of its travel (the larger position limit)
EXCITATION_FLOOR = 0.05


class KalmanEstimator(KernelState):
    """The observer's Python face; its numbers live in an axis block (:mod:`vcmd.kernel.layout`)
    that the compiled tick updates (:func:`vcmd.kernel.estimator.kalman_update`). Same results
    as ``reference_filter()``."""

    kind = "kalman"

    s = vector(L.EST_X, 5, "bias-free state [x, x', x_prev, e, f]")
    V = vector(L.EST_V0, 5, "d s / d dR")
    W = vector(L.EST_W0, 5, "d s / d dk")
    dr = scalar(L.EST_DR)
    p_dr = scalar(L.EST_P_DR)
    dk = scalar(L.EST_DK, "the stiffness error as tracked: k = k0 + dk [N/m]")
    p_dk = scalar(L.EST_P_DK)
    force_n = scalar(L.EST_F, "the external force as estimated (track_force) [N]")
    position = scalar(L.EST_POSITION, "the latest position estimate [m]")
    velocity = scalar(L.EST_VELOCITY)
    innovation = scalar(L.EST_INNOVATION)
    resistance_ohm = scalar(L.EST_RESISTANCE, "R0 + dR: the coil resistance as tracked [ohm]")
    v_offset = scalar(L.EST_V_OFFSET)
    i_offset = scalar(L.EST_I_OFFSET)
    v_prev = scalar(L.EST_V_PREV)
    i_prev = scalar(L.EST_I_PREV)
    started = flag(L.EST_STARTED)
    models_amplifier = flag(L.EST_AMP_ON, "whether the amplifier's slew inside a tick is modelled")
    track = flag(L.EST_TRACK)
    track_stiffness = flag(L.EST_TRACK_K)
    nonlinear = flag(L.EST_NL_ON, "whether the model has alpha(x), k(x) (vcmd.estimators.nonlinear)")
    _acc_n = counter(L.EST_ACC_N)
    _acc_ss = scalar(L.EST_ACC_SS)
    _acc_sr = scalar(L.EST_ACC_SR)
    _acc_kk = scalar(L.EST_ACC_KK)
    _acc_rk = scalar(L.EST_ACC_RK)
    _acc_kr = scalar(L.EST_ACC_KR)
    _block = counter(L.EST_BLOCK)
    step_ticks = counter(L.EST_STEP_TICKS, "how long a detected force step is measured [ticks]")

    def __init__(self, coil: CoilConfig, stage: StageConfig, est: EstimatorConfig, dt: float,
                 voltage_noise_v: float, current_noise_a: float, amplifier: AmplifierConfig | None = None,
                 sampled_l_error: float = 0.25):
        super().__init__()
        if est.track_force is None:
            est = replace(est, track_force=track_force_by_default(amplifier, dt))
        if est.track_stiffness is None:
            est = replace(est, track_stiffness=track_stiffness_by_default(amplifier))
        self.coil, self.stage, self.config = coil, stage, est
        self.d = design(coil, stage, est, dt, voltage_noise_v, current_noise_a)
        self.noise = (voltage_noise_v, current_noise_a)     # what it was tuned for
        self.dt = dt
        self.alpha = coil.force_constant_n_per_a
        self.r0 = coil.resistance_ohm
        self.inductance = coil.inductance_h
        F, B, K = self.d.F, self.d.B, self.d.K
        ws, b = self._ws, self._b
        ws[b + L.EST_KIND] = KIND_KALMAN
        ws[b + L.EST_ALPHA], ws[b + L.EST_R0], ws[b + L.EST_L] = self.alpha, self.r0, self.inductance
        ws[b + L.EST_ALPHA_X] = self.alpha          # (alpha at the estimate: nonlinear_at, with a polynomial)
        ws[b + L.EST_STIFFNESS] = stage.stiffness_n_per_m
        ws[b + L.EST_K0:b + L.EST_K4 + 1] = K[:, 0]
        ws[b + L.EST_DT] = dt
        self._amp_steps = amplifier_model.install(ws, b, amplifier, dt)
        #: what one model step of the nominal period needs, in the order the kernel reads it
        self._nominal = tuple(float(v) for v in (F[0, 0], F[0, 1], F[1, 0], F[1, 1],
                                                 B[0, 0], B[0, 1], B[1, 0], B[1, 1])) + (dt, 0.5 * dt) \
            + tuple(float(v) for v in (F[0, 4], F[1, 4], F[4, 4]))
        self._step = self._nominal
        self._steps: dict[int, tuple[float, ...]] = {}   # other intervals, by whole microseconds
        self._a, self._b_cont = stage_matrices(stage)
        self.track = est.track_resistance
        ws[b + L.EST_Q_R] = float(self.d.q_resistance)
        ws[b + L.EST_SIGMA_R] = float(self.d.resistance_innovation_var)
        ws[b + L.EST_BLOCK] = max(1, int(round(est.resistance_update_s / dt)))
        block_s = ws[b + L.EST_BLOCK] * dt
        ws[b + L.EST_BLOCK_S] = block_s
        ws[b + L.EST_RATE_KEEP] = math.exp(-block_s / RATE_FORGET_S)
        ws[b + L.EST_P_DR0] = self.d.p_resistance0
        self.track_stiffness = est.track_stiffness
        ws[b + L.EST_Q_K] = float(self.d.q_stiffness)
        ws[b + L.EST_P_DK0] = float(self.d.p_stiffness0)
        # the share of the coil's L di term the sampled measurement misses while the current slews
        # (protection.model_check_inductance_error, which the model check allows for): the dk
        # filter and the force-step detector weigh such ticks down by it
        ws[b + L.EST_SLEW_K] = (sampled_l_error * coil.inductance_h / self.alpha) ** 2 / float(self.d.innovation_var)
        ws[b + L.EST_SIGMA_K] = float(self.d.stiffness_innovation_var)
        ws[b + L.EST_DK_MAX] = est.stiffness_bound * stage.stiffness_n_per_m
        ws[b + L.EST_DK_MASS] = est.payload_bound * stage.mass_kg
        ws[b + L.EST_DK_BLEND] = 1.0 - math.exp(-dt / STIFFNESS_BLEND_S)
        ws[b + L.EST_DKE_KEEP] = math.exp(-dt / STIFFNESS_EVIDENCE_S)
        ws[b + L.EST_DKE_LIMIT] = est.stiffness_evidence_sigma2
        ws[b + L.EST_DKE_WARM] = STIFFNESS_WARM_SIGMA2
        ws[b + L.EST_DK_RATE_MAX] = DK_RATE_MAX_PER_S * stage.stiffness_n_per_m
        ws[b + L.EST_DK_PIN_S] = DK_PINNED_S
        ws[b + L.EST_STEP_WAIT_MAX] = round(STEP_WAIT_S / dt)
        ws[b + L.EST_STEP_LET_GO] = round(STEP_LET_GO_S / dt)
        # (0 where dR is not tracked: it never moves, and the reset's presumption that it does,
        # kernel.estimator.kalman_reset, would otherwise hold the force-step detector for good)
        ws[b + L.EST_DR_RATE_MAX] = DR_RATE_MAX_PER_S * coil.resistance_ohm if est.track_resistance else 0.0
        ws[b + L.EST_DR_RATE_RESET] = ws[b + L.EST_DR_RATE_MAX] * math.exp(DR_PRESUMED_S / RATE_FORGET_S)
        ws[b + L.EST_EXC_LAMBDA] = math.exp(-dt / EXCITATION_S)
        ws[b + L.EST_EXC_W2_MIN] = (est.stiffness_min_frequency_ratio * stage.natural_frequency_rad_s) ** 2
        self.track_force = est.track_force
        if est.track_force:
            ws[b + L.EST_CUSUM_LIMIT] = est.force_step_sigma
            ws[b + L.EST_CUSUM_DRIFT] = est.force_step_drift_sigma
            ws[b + L.EST_STEP_TICKS] = max(1, int(round(est.force_step_s / dt)))
            ws[b + L.EST_INV_SIGMA] = 1.0 / math.sqrt(self.d.innovation_var)
            ws[b + L.EST_DF_PRIOR] = self.d.innovation_var / est.force_step_n ** 2
            ws[b + L.EST_DF_MAX] = est.force_step_max_n
            ws[b + L.EST_STEP_BLEND] = 1.0 - math.exp(-dt / STEP_BLEND_S)
            ws[b + L.EST_SIG:b + L.EST_SIG + L.STEP_HISTORY] = step_signature(self.d, L.STEP_HISTORY)
        self.resistance_ohm = self.r0

    @property
    def _step(self) -> tuple[float, ...]:
        """The model step the next update takes: Phi, B and h for the nominal dt or a late tick's
        (the tuple set last; the kernel reads its copy in the axis block)."""
        return self._step_now

    @_step.setter
    def _step(self, step: tuple[float, ...]) -> None:
        self._step_now = step
        b = self._b + L.EST_STEP
        self._ws[b:b + 13] = step

    # -- state ---------------------------------------------------------------------------------
    def reset(self, v: float, i: float, x0: float | None = None) -> None:
        """Start from a sample taken with the stage at rest (x from the static deflection)."""
        kalman_reset(self._ws, self._b, float(v), float(i), 0.0 if x0 is None else float(x0), x0 is not None)

    def set_offsets(self, voltage_v: float, current_a: float) -> None:
        """Converter offsets measured with the amplifier disabled (subtracted from every sample)."""
        self.v_offset, self.i_offset = voltage_v, current_a

    def set_travel(self, travel_m: float) -> None:
        """The axis's travel (its larger position limit) [m]: the stiffness gate counts the
        stage's excursion as at least EXCITATION_FLOOR of it (_stiffness_excited)."""
        self._ws[self._b + L.EST_EXC_X2_MIN] = (EXCITATION_FLOOR * travel_m) ** 2

    def hold_force_steps(self, held: bool) -> None:
        """Stop (``held``) or restart the force-step detector, forgetting any step it was
        measuring. Open loop, while commissioning drives the axis with its excitation, the model
        is the rough one being measured, and its errors look like forces: on a bench 2-3 % off
        the config in R, L, alpha and k, the electrical test's first square-wave edges measured
        as a 5.7 N step and tripped "external force implausible" (tests/test_identify.py). The
        model check is off there for the same reason (Controller.set_excitation)."""
        ws, b = self._ws, self._b
        ws[b + L.EST_CUSUM_LIMIT] = 0.0 if held or not self.track_force else self.config.force_step_sigma
        for at in L.EST_FORCE_STEP_STATE:
            ws[b + at] = 0.0

    def set_interval(self, h: float) -> None:
        """Make the next updates step the model over ``h`` seconds instead of the nominal dt.

        For a host-paced loop whose tick started late: its sample was taken late, so the time
        since the previous sample is not dt (and the tick after it is correspondingly short).
        Phi and Gamma for ``h`` come from the same first-order-hold discretisation as the
        design, rounded to whole microseconds and cached; the steady-state gain K stays (it
        changes little over such an interval; what drifts with a wrong dt is the state).
        ``h`` within half a microsecond of dt is the nominal step itself.
        """
        key = int(round(h * 1e6))
        self._amp_steps.put_interval(self._ws, self._b, h)     # (the amplifier model steps over h too)
        if key == int(round(self.dt * 1e6)) or key <= 0:
            self._step = self._nominal
            return
        step = self._steps.get(key)
        if step is None:
            if len(self._steps) >= _MAX_CACHED_INTERVALS:
                self._steps.clear()
            step = self._steps[key] = _model_step(self._a, self._b_cont, key * 1e-6, self.track_force)
        self._step = step

    def _update_resistance(self) -> None:
        """Fold a block's innovations into dR (information form; exact for a one-tick block).

        ``dR`` is held over the block and the random walk is added once per block: dR
        changes over seconds, and a block of ``resistance_update_s`` costs the hot path two
        multiply-adds per tick instead of a gain computation.
        """
        kalman_update_resistance(self._ws, self._b)

    # -- the per-tick update -------------------------------------------------------------------
    def update(self, v: float, i: float, u_prev: float | None = None) -> float:
        """Fold in one sample; return the position estimate [m]. ``u_prev`` is the command held
        over the tick that ended at this sample, for the amplifier model (none: no correction)."""
        amplifier_model.advance(self, u_prev)
        return kalman_update(self._ws, self._b, float(v), float(i))


def step_signature(d: KalmanDesign, ticks: int) -> np.ndarray:
    """S_f(j): the bias-free filter's innovation j ticks after a unit force step began, for
    j < ``ticks`` (V = (I - K H)(F V + G), S_f = H (F V + G), from V = 0)."""
    F, H, K = d.F[:4, :4], d.H[:, :4], d.K[:4]
    G = d.F[:4, 4:5]
    V = np.zeros((4, 1))
    out = np.empty(ticks)
    for j in range(ticks):
        U = F @ V + G
        out[j] = (H @ U).item()
        V = U - K * out[j]
    return out


#: distinct off-nominal intervals kept (a late tick and the short one after it make two)
_MAX_CACHED_INTERVALS = 4096


def _model_step(a: np.ndarray, b: np.ndarray, h: float, track_force: bool) -> tuple[float, ...]:
    """Phi and B of the bias-free filter for a step of ``h`` seconds, as update() unpacks them.

    ``B = [G0 - G1, G1]`` for the control vector ``[u(n-1), u(n)]``, as in :func:`design`;
    then how a force held over the step moves [x, x'], and what is left of the force state
    after it (zero without one).
    """
    phi, g0, g1 = discretise_foh(a, b, h)
    b0, b1 = (g0 - g1)[:, 0], g1[:, 0]
    force = (float(g0[0, 0]), float(g0[1, 0]), 1.0 if track_force else 0.0)
    return tuple(float(v) for v in (phi[0, 0], phi[0, 1], phi[1, 0], phi[1, 1],
                                    b0[0], b1[0], b0[1], b1[1])) + (h, 0.5 * h) + force


def reference_filter(coil: CoilConfig, stage: StageConfig, est: EstimatorConfig, dt: float,
                     voltage_noise_v: float, current_noise_a: float):
    """The same observer as a plain filterpy ``KalmanFilter`` with dR as a sixth state.

    State ``[x, x', x_prev, e, f, dR]``. Returns ``(kf, step)`` where
    ``step(kf, v, i, v_prev, i_prev)`` runs one predict/update and returns the position.
    Slow and general; for tests and as the definition of what :class:`KalmanEstimator`
    computes. (The stiffness error enters the dynamics multiplied by x, so it has no linear
    filter to be held against; tests/test_estimators.py checks what it converges to.)
    """
    from filterpy.kalman import KalmanFilter

    d = design(coil, stage, est, dt, voltage_noise_v, current_noise_a)
    alpha, L, R0 = coil.force_constant_n_per_a, coil.inductance_h, coil.resistance_ohm
    kf = KalmanFilter(dim_x=6, dim_z=1, dim_u=2)
    kf.F = np.eye(6)
    kf.F[:5, :5] = d.F
    kf.B = np.zeros((6, 2))
    kf.B[:5] = d.B
    kf.Q = np.zeros((6, 6))
    kf.Q[:5, :5] = d.Q
    kf.Q[5, 5] = d.q_resistance
    kf.R = d.R.copy()
    kf.P = np.zeros((6, 6))
    kf.P[:5, :5] = d.P_post
    kf.P[5, 5] = d.p_resistance0

    def step(kf, v, i, v_prev, i_prev):
        kf.predict(u=np.array([[alpha * i_prev], [alpha * i]]))           # x = F x + B u
        c = 0.5 * dt * (i + i_prev) / alpha
        z = (0.5 * dt * (v + v_prev) - L * (i - i_prev)) / alpha - R0 * c
        H = np.array([[1.0, 0.0, -1.0, dt, 0.0, c if est.track_resistance else 0.0]])
        kf.update(np.array([[z]]), H=H)                                    # y = z - H x
        return float(kf.x[0, 0])

    return kf, step
