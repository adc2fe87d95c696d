"""Commissioning: the coil and stage parameters, measured from recordings.

Three tests, each a pure function of sampled arrays (numpy/scipy only):

``electrical``
    R and L from a current square wave (both polarities), as ODrive's motor
    calibration does: the plateaus fix R, the transitions fix L.
``step``
    A current step with a validation encoder ``x``: log decrement -> zeta,
    omega_n (the paper's section 4 with its slips corrected, see
    :mod:`vcmd.model`), k from the static deflection, m = k / omega_n^2,
    c = 2 zeta sqrt(k m), refined by a least-squares fit of the whole
    response (which also covers overdamped stages, where log decrement is
    impossible).
``sweep``
    A current chirp with only ``v`` and ``i``: a fit of the coil model
    ``v = R i + L di/dt + alpha x'`` with the stage ``m x'' + c x' + k x =
    alpha i``, i.e. of the impedance ``Z(jw) = R + jwL + jw alpha^2 / (k - m w^2
    + jwc)``. The data fix alpha^2/m, k/m and c/m; the weighed mass fixes the
    scale.

Why the fits are pointwise and use a model of the current loop: the voltage
relation ``v = R i + L i'`` holds at every instant, but ``i'`` at the sample
instants is *not* the derivative of the sampled current. The DAC holds each
command for a tick and a fast current loop (2 kHz next to a 10 kHz sample
rate) answers every such step inside the tick, so the sampled signals miss a
sub-sample wiggle that always has the same phase. Integrating v with the
trapezoid rule (or differentiating i) then reads L about 12 % low, at every
frequency, so no spectrum can separate it. When the recording has the command
column ``u`` (every vcmd recording does), :func:`current_loop` fits the
amplifier's response to its held command and gives ``i'`` at the sample
instants exactly; without ``u`` the sampled derivative is used and the result
says so.

Every value comes with a 1-sigma uncertainty (from the fit's Jacobian, with
the residuals' correlation accounted for, or from the spread between
segments, whichever is larger) and the fit quality. Input that cannot give a
trustworthy answer raises a one-line :class:`RecordingError` naming the
reason instead of returning a wrong number.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import signal
from scipy.linalg import expm
from scipy.optimize import least_squares

from . import model
from .config import AxisConfig, CoilConfig, StageConfig
from .errors import RecordingError

TESTS = ("electrical", "step", "sweep")

#: a run of at least this many identical samples at a column's extreme is a clipped converter
CLIP_RUN = 20
#: an identified value whose 1-sigma is larger than this fraction is not identified at all
MAX_RELATIVE_SIGMA = 0.1


@dataclass
class Result:
    """What a test measured: pasteable ``coil``/``stage`` sections and how far to trust them."""

    test: str
    coil: dict[str, float] | None = None
    stage: dict[str, float] | None = None
    #: 1-sigma of each measured value, under the same section and key
    uncertainty: dict[str, dict[str, float]] = field(default_factory=dict)
    #: keys copied from the config because this test does not measure them
    from_config: list[str] = field(default_factory=list)
    quality: dict[str, float] = field(default_factory=dict)
    details: dict[str, object] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)


# -- input checks -------------------------------------------------------------------------------

def noise_sigma(values: np.ndarray) -> float:
    """Robust white-noise estimate: MAD of the third difference.

    The third difference passes white noise with variance 20 sigma^2 but a signal only as
    (w dt)^3, so a sweep to a tenth of the sample rate hardly shows; the median ignores the
    few samples of a step.
    """
    if len(values) < 8:
        return 0.0
    d = np.diff(values, 3)
    return float(np.median(np.abs(d - np.median(d))) / 0.6745 / math.sqrt(20.0))


def check_not_clipped(name: str, values: np.ndarray, where: str = "") -> None:
    """Refuse a column whose samples stick at its extreme: a converter at its rail or full scale.

    A clipped converter returns the same code for as long as the signal stays beyond its
    range: either one long run, or (a clipped spike on every transition) the extreme code far
    more often than the codes just below it. A live, noisy signal reaches its extreme once or
    a few times, in the tail of its noise. A column without any noise at all (an ideal
    simulation) cannot be judged this way and is let through.
    """
    if len(values) < CLIP_RUN:
        return
    if np.mean(np.diff(values) == 0.0) > 0.5:
        return                              # noise-free data: flat plateaus are not clipping
    sig = max(noise_sigma(values), 1e-12)
    for extreme in (np.max(values), np.min(values)):
        stuck = values == extreme
        count = int(stuck.sum())
        if count < 10:
            continue
        edges = np.diff(np.concatenate(([0], stuck.astype(np.int8), [0])))
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
        longest = int(np.max(ends - starts))
        near = int(np.sum(np.abs(values - extreme) <= 5 * sig))
        if longest >= CLIP_RUN or count >= 0.5 * near:
            row = int(starts[np.argmax(ends - starts)]) + 1
            raise RecordingError(f"{where}column {name!r} is clipped: {count} samples stuck at {extreme:.6g} "
                                 f"(longest run {longest}, from usable row {row}): a converter at its rail or "
                                 f"full scale; record again with a smaller excitation or a larger range")


# -- models shared by the tests -----------------------------------------------------------------

def _discrete_filter(a_m: np.ndarray, b_m: np.ndarray, c_m: np.ndarray, dt: float,
                     hold: str) -> tuple[np.ndarray, np.ndarray]:
    """Transfer function ``(num, den)`` of the exactly sampled ``x' = A x + B u, y = C x``.

    ``hold="zoh"``: ``u[n]`` is held from sample n to n+1 (a DAC command, the loop writes after
    it reads). ``hold="foh"``: ``u`` is joined linearly between samples (a measured, smooth
    current).
    """
    n = a_m.shape[0]
    if hold == "zoh":
        block = np.zeros((n + 1, n + 1))
        block[:n, :n], block[:n, n:] = a_m * dt, b_m * dt
        e = expm(block)
        ad, bd, dd = e[:n, :n], e[:n, n:], np.zeros((1, 1))
    else:
        phi, g0, g1 = model.discretise_foh(a_m, b_m, dt)
        # s(n) = phi s(n-1) + g1 u(n) + (g0 - g1) u(n-1); with xi = s - g1 u it is standard
        ad, bd, dd = phi, phi @ g1 + g0 - g1, c_m @ g1
    num, den = signal.ss2tf(ad, bd, c_m, dd)
    return num[0], den


def _stage_matrices(b: float, d: float, loop: "CurrentLoop | None") -> tuple[np.ndarray, np.ndarray]:
    """``y'' + d y' + b y = i``, with ``i`` the input or, given ``loop``, the current loop's output."""
    if loop is None:
        return np.array([[0.0, 1.0], [-b, -d]]), np.array([[0.0], [1.0]])
    w0, z0 = 2 * math.pi * loop.bandwidth_hz, loop.damping
    a_m = np.array([[0.0, 1.0, 0.0, 0.0],
                    [-w0 * w0, -2 * z0 * w0, 0.0, 0.0],
                    [0.0, 0.0, 0.0, 1.0],
                    [1.0, 0.0, -b, -d]])
    b_m = np.array([[0.0], [loop.gain * w0 * w0], [0.0], [0.0]])
    return a_m, b_m


def second_order(u: np.ndarray, dt: float, b: float, d: float, *, velocity: bool = False,
                 loop: "CurrentLoop | None" = None) -> np.ndarray:
    """``y`` (or ``y'``) of ``y'' + d y' + b y = i`` from rest, at the sample instants.

    Without ``loop``, ``u`` is the measured current, joined linearly between samples. With
    ``loop``, ``u`` is the held command and the current is the fitted loop's response to it,
    which is what the stage really felt between the samples (it matters when the stage is
    fast, as the Table 1 stage's c/m = 2950 rad/s is).
    """
    a_m, b_m = _stage_matrices(b, d, loop)
    c_m = np.zeros((1, a_m.shape[0]))
    c_m[0, -1 if velocity else -2] = 1.0
    return signal.lfilter(*_discrete_filter(a_m, b_m, c_m, dt, "zoh" if loop else "foh"), u)


@dataclass
class CurrentLoop:
    """The amplifier's current response to its held command, fitted; ``di`` is i' at the samples."""

    bandwidth_hz: float
    damping: float
    gain: float
    model_i: np.ndarray
    di: np.ndarray
    r_squared: float


def _loop_outputs(u: np.ndarray, dt: float, w0: float, z0: float) -> tuple[np.ndarray, np.ndarray]:
    a_m = np.array([[0.0, 1.0], [-w0 * w0, -2.0 * z0 * w0]])
    b_m = np.array([[0.0], [w0 * w0]])
    return tuple(signal.lfilter(*_discrete_filter(a_m, b_m, np.eye(2)[[row]], dt, "zoh"), u) for row in (0, 1))


def current_loop(u: np.ndarray, i: np.ndarray, dt: float) -> CurrentLoop:
    """Fit ``i = g w0^2 / (s^2 + 2 z0 w0 s + w0^2) u + offset`` with ``u`` held for each tick.

    The command ``u[n]`` acts from sample n to n+1 (the loop writes after it reads). A
    second-order loop is what a PI current loop behind a reconstruction filter is. Only fast
    command changes show the loop: a test that has none (a slow chirp) should start with a
    short square-wave burst, as the live sweep does.
    """
    us, is_ = u, i

    def linear(w0, z0):
        y, _ = _loop_outputs(us, dt, w0, z0)
        a = np.column_stack([y, np.ones_like(y)])
        coef, *_ = np.linalg.lstsq(a, is_, rcond=None)
        return coef, float(np.sum((a @ coef - is_) ** 2))

    nyquist = 0.5 / dt
    best = None
    for f0 in np.geomspace(20.0, 2.0 * nyquist, 16):
        for z0 in (0.7, 1.0, 1.4):
            coef, cost = linear(2 * math.pi * f0, z0)
            if best is None or cost < best[0]:
                best = (cost, 2 * math.pi * f0, z0, coef)
    _, w0, z0, coef = best

    def resid(p):
        y, _ = _loop_outputs(us, dt, math.exp(p[0]), p[1])
        return p[2] * y + p[3] - is_

    fit = least_squares(resid, [math.log(w0), z0, coef[0], coef[1]],
                        bounds=([math.log(1.0), 0.05, 0.1, -np.inf], [math.log(40 * nyquist), 20.0, 10.0, np.inf]),
                        x_scale=[0.1, 0.1, 0.01, 1e-4])
    w0, z0, g, off = math.exp(fit.x[0]), fit.x[1], fit.x[2], fit.x[3]
    y, dy = _loop_outputs(u, dt, w0, z0)
    model_i = g * y + off
    return CurrentLoop(bandwidth_hz=w0 / (2 * math.pi), damping=z0, gain=g, model_i=model_i, di=g * dy,
                       r_squared=_r_squared(i, model_i))


def _r_squared(y: np.ndarray, fit: np.ndarray) -> float:
    ss = float(np.sum((y - np.mean(y)) ** 2))
    return 1.0 - float(np.sum((y - fit) ** 2)) / ss if ss > 0 else float("nan")


def _nrmse(y: np.ndarray, fit: np.ndarray) -> float:
    span = float(np.ptp(y))
    return math.sqrt(float(np.mean((y - fit) ** 2))) / span if span > 0 else float("nan")


def _covariance(jac: np.ndarray, res: np.ndarray, n_params: int) -> np.ndarray:
    """Parameter covariance for coloured residuals: the sandwich ``H^-1 J' S J H^-1``.

    Fit residuals are rarely white (ground vibration rings the stage at its own resonance,
    quantisation, small model errors), and the plain ``s^2 (J'J)^-1`` would then be far too
    optimistic. ``S`` is the residuals' smoothed periodogram, applied in the frequency domain
    where it is diagonal.
    """
    n = len(res)
    jf = np.fft.rfft(jac, axis=0)
    power = np.abs(np.fft.rfft(res - np.mean(res))) ** 2
    power = np.convolve(power, np.ones(3) / 3, mode="same")
    weight = np.full(len(power), 2.0)
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0
    middle = np.real((np.conj(jf) * (weight * power)[:, None]).T @ jf) / n ** 2
    inv = np.linalg.pinv(jac.T @ jac)
    dof = n / max(1, n - n_params)
    return inv @ middle @ inv * dof


def _propagate(func: Callable[[np.ndarray], np.ndarray], p: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """1-sigma of ``func(p)`` by the delta method (numerical Jacobian)."""
    f0 = np.asarray(func(p), dtype=float)
    jac = np.zeros((len(f0), len(p)))
    for k in range(len(p)):
        h = 1e-6 * max(abs(p[k]), 1e-12)
        q = p.copy()
        q[k] += h
        jac[:, k] = (np.asarray(func(q), dtype=float) - f0) / h
    return np.sqrt(np.maximum(np.diag(jac @ cov @ jac.T), 0.0))


def _derivative(i: np.ndarray, dt: float) -> np.ndarray:
    return np.gradient(i, dt)


def _current_loop_or_none(u: np.ndarray | None, i: np.ndarray, dt: float, result: Result,
                          what: str = "L") -> CurrentLoop | None:
    """The fitted current loop when the command is known (and varies); None otherwise."""
    if u is None or not np.ptp(u) > 0:
        result.notes.append(f"no command column 'u': {what} is from the sampled current alone, which is "
                            "biased when the current loop is fast next to the sample rate")
        return None
    loop = current_loop(u, i, dt)
    result.details["current_loop"] = {"bandwidth_hz": loop.bandwidth_hz, "damping_ratio": loop.damping,
                                      "gain": loop.gain, "r_squared": loop.r_squared}
    if not loop.r_squared > 0.999:
        raise RecordingError(f"the current does not follow its command as a linear current loop "
                             f"(R^2 = {loop.r_squared:.5f}): the amplifier saturated or the command "
                             f"column 'u' is not this axis's")
    return loop


def _loop_derivative(loop: CurrentLoop | None, i: np.ndarray, dt: float) -> np.ndarray:
    """i' at the samples: the loop model's (which knows the held command's sub-sample wiggle)
    plus the derivative of what the model leaves over (smooth: mostly the back-EMF's push on
    the loop, which a command-only model cannot know)."""
    if loop is None:
        return _derivative(i, dt)
    return loop.di + _derivative(i - loop.model_i, dt)


def _expected_residual_v(v: np.ndarray, i: np.ndarray, dt: float, r_ohm: float, l_h: float) -> float:
    """The residual the coil model should leave: the converters' noise through v = R i + L i'.

    (i' takes the current noise through a central difference: sigma_i / (sqrt(2) dt).)
    """
    sig_v, sig_i = noise_sigma(v), noise_sigma(i)
    return math.sqrt(sig_v ** 2 + (r_ohm * sig_i) ** 2 + (l_h * sig_i / (math.sqrt(2) * dt)) ** 2)


def _segment_sigma(fit_segment: Callable[[slice], np.ndarray], n: int, parts: int = 8) -> np.ndarray | None:
    """Spread of a linear fit between ``parts`` contiguous segments, as a 1-sigma of the whole."""
    edges = np.linspace(0, n, parts + 1).astype(int)
    values = []
    for a, b in zip(edges[:-1], edges[1:]):
        try:
            values.append(fit_segment(slice(a, b)))
        except np.linalg.LinAlgError:
            return None
    values = np.array(values)
    return np.std(values, axis=0, ddof=1) / math.sqrt(parts)


# -- electrical ---------------------------------------------------------------------------------

def electrical(v: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig,
               u: np.ndarray | None = None) -> Result:
    """R and L from a current square wave with both polarities, the stage at (or near) rest.

    Fits ``v = R i + L i' + V0 + g alpha x'`` at every sample: the plateaus fix R (and V0,
    which takes up both converters' offsets, so both polarities are averaged by
    construction), the transitions fix L. ``alpha x'`` is the back-EMF of the configured stage
    driven by the measured current; its scale ``g`` is fitted when the stage moves enough to
    tell, so a rough stage config does not bias R.
    """
    result = Result(test="electrical")
    sig_i, sig_v = noise_sigma(i), noise_sigma(v)
    high, low = np.percentile(i, 95), np.percentile(i, 5)
    if not (high > 0 > low):
        raise RecordingError("electrical test needs the current in both polarities (a square wave "
                             f"about zero); it spans {low:.4g} .. {high:.4g} A")
    amplitude = 0.5 * (high - low)
    if amplitude < 200 * max(sig_i, 1e-12) or np.ptp(v) < 200 * max(sig_v, 1e-12):
        raise RecordingError(f"too little excitation for the electrical test: current amplitude "
                             f"{amplitude:.3g} A against {sig_i:.2g} A of noise (needs 200x)")
    level = np.where(i > 0.5 * high, 1, np.where(i < 0.5 * low, -1, 0))
    nonzero = level[level != 0]
    transitions = int(np.sum(nonzero[1:] != nonzero[:-1]))
    if transitions < 4:
        raise RecordingError(f"too little excitation for the electrical test: {transitions} polarity "
                             f"changes of the current, needs at least 4 (a square wave)")
    loop = _current_loop_or_none(u, i, dt, result)
    di = _loop_derivative(loop, i, dt)
    alpha = coil.force_constant_n_per_a
    b, d = stage.stiffness_n_per_m / stage.mass_kg, stage.damping_n_s_per_m / stage.mass_kg
    drive = u if loop else i

    def emf_of(theta):
        """alpha x' of the configured alpha and mass with the stage shape ``theta`` (log k/m, log c/m)."""
        return alpha * alpha / stage.mass_kg * second_order(drive, dt, math.exp(theta[0]), math.exp(theta[1]),
                                                            velocity=True, loop=loop)

    theta = np.array([math.log(b), math.log(d)])
    emf = emf_of(theta)
    base = [i, di, np.ones_like(i)]
    names = ["R", "L", "V0"]
    emf_share = float(np.sqrt(np.mean(emf ** 2)) / max(np.sqrt(np.mean(v ** 2)), 1e-12))
    if emf_share > 0.01:
        # the stage moves a lot (an overdamped stage creeping on the plateaus): its back-EMF
        # must not lean on the configured stage, so its shape (k/m, c/m) is fitted too
        names.append("g")
        starts = [theta + np.array([sb, sd]) for sb in (0.0, -0.7, 0.7) for sd in (0.0, -0.7, 0.7)]
        theta, coef, res, jac = _varpro(lambda th: np.column_stack(base + [emf_of(th)]), v, starts,
                                        max(float(np.sqrt(np.mean(v ** 2))), 1e-12))
        emf = emf_of(theta)
        columns = base + [emf]
        a = np.column_stack(columns)
        cov = _covariance(jac, res, len(coef) + 2)
        sigma = np.sqrt(np.diag(cov))[:len(coef)]
        result.details["stage_shape_from_back_emf"] = {"k_over_m": math.exp(theta[0]),
                                                       "c_over_m": math.exp(theta[1])}
    else:
        columns = base + ([emf] if emf_share > 0.002 else [])
        if emf_share > 0.002:
            names.append("g")
        a = np.column_stack(columns)
        coef = np.linalg.lstsq(a, v, rcond=None)[0]
        res = v - a @ coef
        sigma = np.sqrt(np.diag(_covariance(a, res, len(coef))))

    def fit(part: slice) -> np.ndarray:
        return np.linalg.lstsq(a[part], v[part], rcond=None)[0]

    spread = _segment_sigma(fit, len(v))
    if spread is not None:
        sigma = np.maximum(sigma, spread)
    r_ohm, l_h = float(coef[0]), float(coef[1])
    if loop is not None:
        # how much L depends on the loop model: refit with the model's derivative alone
        alt = np.column_stack([i, loop.di] + columns[2:])
        l_alt = float(np.linalg.lstsq(alt, v, rcond=None)[0][1])
        sigma[1] = math.hypot(sigma[1], l_alt - l_h)
        result.details["inductance_loop_model_only_h"] = l_alt
    if not (r_ohm > 0 and l_h >= 0):
        raise RecordingError(f"electrical test fit is unphysical (R = {r_ohm:.4g} ohm, L = {l_h:.4g} H): "
                             "is this a current square wave with the stage at rest?")
    result.coil = {"resistance_ohm": r_ohm, "inductance_h": l_h,
                   "force_constant_n_per_a": coil.force_constant_n_per_a}
    result.from_config = ["coil.force_constant_n_per_a"]
    result.uncertainty = {"coil": {"resistance_ohm": float(sigma[0]), "inductance_h": float(sigma[1])}}
    result.quality = {"nrmse": _nrmse(v, a @ coef), "r_squared": _r_squared(v, a @ coef),
                      "residual_rms_v": float(np.sqrt(np.mean(res ** 2)))}
    result.details.update({"current_amplitude_a": float(amplitude), "polarity_changes": transitions,
                           "voltage_offset_v": float(coef[2]),
                           "back_emf_share_of_voltage": emf_share})
    ratio = result.quality["residual_rms_v"] / max(_expected_residual_v(v, i, dt, r_ohm, l_h), 1e-12)
    result.quality["residual_over_noise"] = ratio
    if ratio > 2:
        result.notes.append(f"the residual is {ratio:.2g} times what the converters' noise explains: something "
                            "the coil model lacks is in this recording; trust the values less than their sigma")
    if "g" in names:
        g = float(coef[names.index("g")])
        result.details["back_emf_scale_vs_config"] = g
        how = ("its shape fitted too" if "stage_shape_from_back_emf" in result.details
               else "with the configured stage's shape")
        result.notes.append(f"the stage moved: its back-EMF ({100 * emf_share:.2g} % of the voltage) was "
                            f"fitted, {how}, scale {g:.3g}")
    return result


# -- step ---------------------------------------------------------------------------------------

def _find_step(i: np.ndarray, sig_i: float) -> tuple[int, float, float]:
    """Index of the largest current step, the current before it and the step size."""
    n = len(i)
    base = float(np.median(i[: max(5, n // 50)]))
    dev = i - base
    peak = float(dev[np.argmax(np.abs(dev))])
    if abs(peak) < 50 * max(sig_i, 1e-12):
        raise RecordingError(f"no current step found: the current moves {abs(peak):.3g} A from its start, "
                             f"against {sig_i:.2g} A of noise (needs 50x)")
    at = int(np.argmax(np.abs(dev) > 0.5 * abs(peak)))
    base = float(np.median(i[:max(1, at - 2)])) if at > 2 else base
    after = i[at:]
    size = float(np.median(after[len(after) // 2:])) - base
    return at, base, size


def _peaks(y: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of ``y`` that stand clear of the noise."""
    sig = noise_sigma(y)
    idx, _ = signal.find_peaks(y, prominence=max(10 * sig, 1e-3 * np.ptp(y)))
    return idx


def log_decrement_estimate(t: np.ndarray, x: np.ndarray, x_final: float) -> dict | None:
    """The paper's section 4 on a step response: peaks -> delta -> zeta, omega_n (corrected formulas)."""
    y = x - x_final
    if y[np.argmax(np.abs(y))] < 0:
        y = -y
    peaks = _peaks(y)
    peaks = peaks[y[peaks] > 0]
    if len(peaks) < 2:
        return None
    n = len(peaks) - 1
    delta = model.log_decrement(float(y[peaks[0]]), float(y[peaks[-1]]), n)
    zeta = model.damping_ratio_from_log_decrement(delta)
    omega_d = 2 * math.pi * n / float(t[peaks[-1]] - t[peaks[0]])
    return {"peaks": int(len(peaks)), "log_decrement": delta, "damping_ratio": zeta,
            "damped_frequency_rad_s": omega_d,
            "natural_frequency_rad_s": model.natural_frequency_from_damped(omega_d, zeta)}


def step(x: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig) -> Result:
    """k, c, m from a current step and the encoder position ``x`` [m].

    The response is fitted as ``x = x0 + K wn^2 / (s^2 + 2 zeta wn s + wn^2) (i - i0)`` driven by
    the *measured* current, so the amplifier's rise and any ripple are in the model. Then
    ``k = alpha / K`` (alpha from the config), ``m = k / wn^2``, ``c = 2 zeta sqrt(k m)``.
    """
    result = Result(test="step")
    t = np.arange(len(x)) * dt
    sig_i, sig_x = noise_sigma(i), noise_sigma(x)
    at, i0, di_step = _find_step(i, sig_i)
    x0_guess = float(np.median(x[:max(1, at)]))
    tail = x[at + (len(x) - at) // 2:]
    dx_guess = float(np.mean(tail)) - x0_guess
    if abs(dx_guess) < 50 * max(sig_x, 1e-12) or dx_guess == 0.0:
        raise RecordingError(f"too little excitation for the step test: the encoder moved {abs(dx_guess):.3g} m "
                             f"against {sig_x:.2g} m of noise (needs 50x)")
    # the stage is driven by the measured current, joined linearly: it includes the back-EMF's
    # push on the current loop, which matters on a fast stage (Table 1: c/m = 2950 rad/s), and
    # the stage itself filters what the sampling misses
    loop = None
    drive = i - i0
    alpha = coil.force_constant_n_per_a
    ld = log_decrement_estimate(t[at:], x[at:], x0_guess + dx_guess)
    starts = [(stage.natural_frequency_rad_s, stage.damping_ratio)]
    if ld:
        starts.insert(0, (ld["natural_frequency_rad_s"], ld["damping_ratio"]))

    def columns_for(drv):
        def columns(theta):
            wn, zeta = math.exp(theta[0]), math.exp(theta[1])
            y = second_order(drv, dt, wn * wn, 2 * zeta * wn, loop=loop)
            return np.column_stack([wn * wn * y, np.ones_like(y)])
        return columns

    if not ld:
        wn, zeta = starts[0]
        starts = [(wn * s, zeta * z) for s in (1.0, 0.5, 2.0) for z in (1.0, 0.3, 3.0)]
    thetas = [np.array([math.log(wn), math.log(max(zeta, 1e-4))]) for wn, zeta in starts]
    scale = max(abs(dx_guess), 1e-12)
    theta, coef, res, jac = _varpro(columns_for(drive), x, thetas, scale)
    p = np.concatenate([coef, theta])             # K, x0, log wn, log zeta
    cov = _covariance(jac, res, len(p))
    gain, wn, zeta = float(p[0]), math.exp(p[2]), math.exp(p[3])

    def physical(q):
        k = alpha / q[0]
        w, z = math.exp(q[2]), math.exp(q[3])
        m = k / (w * w)
        return np.array([k, 2 * z * math.sqrt(k * m), m, w, z])

    values = physical(p)
    sigma = _propagate(physical, p, cov)
    # the Jacobian cannot see a disturbance that rings at the stage's own resonance (ground
    # vibration): the first half of the response, fitted alone, shows how much that moves things
    half = at + (len(x) - at) // 2
    theta_h, coef_h, _, _ = _varpro(columns_for(drive[:half]), x[:half], [theta], scale)
    shift = np.abs(physical(np.concatenate([coef_h, theta_h])) - values)
    sigma = np.hypot(sigma, shift)
    k, c, m = (float(v) for v in values[:3])
    if not (k > 0 and m > 0):
        raise RecordingError("step test fit is unphysical (negative stiffness or mass): is x the encoder "
                             "of this axis, in metres, with the step in this recording?")
    covered = (len(x) - at) * dt
    needed = (4 * math.pi / (wn * math.sqrt(1 - zeta ** 2)) if zeta < 1
              else 3.0 / (wn * (zeta - math.sqrt(zeta * zeta - 1))))
    if covered < needed:
        raise RecordingError(f"too little excitation for the step test: {covered:.3g} s recorded after the step, "
                             f"needs {needed:.3g} s (two periods, or three time constants when overdamped)")
    rel = sigma[:3] / values[:3]
    if np.any(rel > MAX_RELATIVE_SIGMA):
        raise RecordingError("too little excitation for the step test: the response does not determine "
                             f"k, c and m (1-sigma {', '.join(f'{100 * r:.2g} %' for r in rel)})")
    fitted = x - res
    result.stage = {"stiffness_n_per_m": k, "damping_n_s_per_m": c, "mass_kg": m}
    result.uncertainty = {"stage": {"stiffness_n_per_m": float(sigma[0]), "damping_n_s_per_m": float(sigma[1]),
                                    "mass_kg": float(sigma[2])}}
    result.quality = {"nrmse": _nrmse(x, fitted), "r_squared": _r_squared(x, fitted),
                      "residual_rms_m": float(np.sqrt(np.mean(res ** 2)))}
    num = gain * wn * wn
    result.details.update({
        "step_current_a": di_step, "step_at_s": float(at * dt),
        "static_deflection_m": gain * di_step,
        "natural_frequency_rad_s": wn, "natural_frequency_hz": wn / (2 * math.pi), "damping_ratio": zeta,
        "natural_frequency_sigma_rad_s": float(sigma[3]), "damping_ratio_sigma": float(sigma[4]),
        # paper eq. 7: G(s) = K wn^2 / (s^2 + 2 zeta wn s + wn^2), current [A] -> position [m]
        "transfer_function": {"K_m_per_a": gain, "numerator": [num],
                              "denominator": [1.0, 2 * zeta * wn, wn * wn],
                              "text": f"G(s) = {num:.6g} / (s^2 + {2 * zeta * wn:.6g} s + {wn * wn:.6g}) m/A"},
    })
    if ld:
        result.details["log_decrement"] = ld
        result.notes.append(f"log decrement over {ld['peaks']} peaks: zeta = {ld['damping_ratio']:.4g}, "
                            f"omega_n = {ld['natural_frequency_rad_s']:.4g} rad/s; the values above are "
                            "the least-squares fit of the whole response")
    else:
        result.details["log_decrement"] = None
        result.notes.append("log decrement not applicable: the response does not oscillate "
                            f"(zeta = {zeta:.3g}{', overdamped' if zeta >= 1 else ''}); the values are from "
                            "the least-squares fit of the step response")
    return result


# -- sweep --------------------------------------------------------------------------------------

def excited_band(i: np.ndarray, dt: float, fraction: float = 0.05) -> tuple[float, float]:
    """The band the current covers continuously: its median-filtered spectrum above ``fraction``
    of its peak (the median ignores the lines of a square-wave burst)."""
    from scipy.ndimage import median_filter

    spec = np.abs(np.fft.rfft((i - np.mean(i)) * signal.windows.tukey(len(i), 0.05)))
    freqs = np.fft.rfftfreq(len(i), dt)
    smooth = median_filter(spec, size=max(5, len(spec) // 2000) | 1, mode="nearest")
    smooth[0] = 0.0
    above = np.flatnonzero(smooth >= fraction * smooth.max())
    return float(freqs[above[0]]), float(freqs[above[-1]])


def _varpro(columns: Callable[[np.ndarray], np.ndarray], target: np.ndarray, starts: list[np.ndarray],
            scale: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Variable projection: ``target ~ A(theta) c``, c solved linearly for each theta.

    Returns ``theta, c, residual, jacobian`` where the Jacobian is of ``A(theta) c`` with respect
    to ``[c, theta]`` at the optimum (for the covariance).
    """
    def resid(theta):
        a = columns(theta)
        c, *_ = np.linalg.lstsq(a, target, rcond=None)
        return (a @ c - target) / scale

    best = None
    for theta0 in starts:
        cost = float(np.sum(resid(theta0) ** 2))
        if best is None or cost < best[0]:
            best = (cost, theta0)
    fit = least_squares(resid, best[1], method="lm", x_scale=np.full(len(best[1]), 0.05))
    theta = fit.x
    a = columns(theta)
    c, *_ = np.linalg.lstsq(a, target, rcond=None)
    model_out = a @ c
    jac = [a]
    for k in range(len(theta)):
        h = 1e-6
        t2 = theta.copy()
        t2[k] += h
        jac.append(((columns(t2) @ c - model_out) / h)[:, None])
    return theta, c, target - model_out, np.hstack(jac)


def sweep(v: np.ndarray, i: np.ndarray, dt: float, coil: CoilConfig, stage: StageConfig, mass_kg: float,
          u: np.ndarray | None = None) -> Result:
    """R, L, alpha, k, c from a current chirp and the coil's v and i only, ``mass_kg`` weighed.

    Fits ``v = R i + L i' + V0 + a y'`` with ``y'' + d y' + b y = i`` sample by sample (in the
    time domain, so the stage's transients and the end of the record need no windowing), where
    ``a = alpha^2 / m``, ``b = k / m``, ``d = c / m``: linear in R, L, V0, a and solved
    exactly for each (b, d). Starting values come from the spectrum of what R and L leave
    unexplained: its real part peaks at omega_n and is half as high a distance d apart.
    """
    if not mass_kg > 0:
        raise RecordingError("the sweep test needs the weighed moving mass (--mass-kg), > 0")
    result = Result(test="sweep")
    sig_i = noise_sigma(i)
    if np.ptp(i) < 100 * max(sig_i, 1e-12):
        raise RecordingError(f"too little excitation for the sweep test: the current spans {np.ptp(i):.3g} A "
                             f"against {sig_i:.2g} A of noise (needs 100x)")
    f_lo, f_hi = excited_band(i, dt)
    loop = _current_loop_or_none(u, i, dt, result)
    di = _loop_derivative(loop, i, dt)
    ones = np.ones_like(i)

    def columns(theta):
        y = second_order(i, dt, math.exp(theta[0]), math.exp(theta[1]), velocity=True)
        return np.column_stack([i, di, ones, y])

    # the stage is driven by the measured current, joined linearly: what the loop model cannot
    # know (the back-EMF's push on the current) is in it, and the stage filters the rest
    # starting values: the spectrum of the voltage that R and L leave unexplained
    base = np.column_stack([i, di, ones])
    c0, *_ = np.linalg.lstsq(base, v, rcond=None)
    rest = v - base @ c0
    freqs = np.fft.rfftfreq(len(i), dt)
    win = signal.windows.tukey(len(i), 0.05)
    fi = np.fft.rfft(i * win)
    zm = np.fft.rfft(rest * win) / np.where(np.abs(fi) > 0, fi, 1.0)
    band = (freqs >= f_lo) & (freqs <= f_hi)
    re = np.convolve(np.real(zm), np.ones(9) / 9, mode="same")
    re_band = np.where(band, re, -np.inf)
    w_peak = 2 * math.pi * float(freqs[int(np.argmax(re_band))])
    half = band & (re >= 0.5 * re_band.max())
    d_width = 2 * math.pi * float(freqs[half].max() - freqs[half].min()) if half.any() else 0.1 * w_peak
    guesses = [(w_peak, max(d_width, 1e-3 * w_peak)),
               (stage.natural_frequency_rad_s, stage.damping_n_s_per_m / stage.mass_kg)]
    guesses += [(w_peak, 2 * z * w_peak) for z in (0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0)]
    starts = [np.array([2 * math.log(w), math.log(d)]) for w, d in guesses if w > 0 and d > 0]
    scale = max(float(np.sqrt(np.mean(v ** 2))), 1e-12)
    theta, coef, res, jac = _varpro(columns, v, starts, scale)
    p = np.concatenate([coef, theta])             # R, L, V0, a, log b, log d
    cov = _covariance(jac, res, len(p))
    m = float(mass_kg)

    def physical(q):
        return np.array([q[0], q[1], math.sqrt(abs(q[3]) * m), math.exp(q[4]) * m, math.exp(q[5]) * m])

    values = physical(p)
    sigma = _propagate(physical, p, cov)
    r_ohm, l_h, alpha, k, c = (float(x) for x in values)
    if not (p[3] > 0 and r_ohm > 0):
        raise RecordingError("sweep fit is unphysical (no back-EMF or negative resistance): did the stage "
                             "move, and is this the coil of this axis?")
    wn = math.sqrt(k / m)
    fn = wn / (2 * math.pi)
    if not (f_lo / 1.1 <= fn <= f_hi * 1.1):
        raise RecordingError(f"too little excitation for the sweep test: the sweep covers {f_lo:.3g}-{f_hi:.3g} Hz "
                             f"but the stage resonates at about {fn:.3g} Hz; sweep across it")
    if not 0.5 < r_ohm / coil.resistance_ohm < 2.0:
        # a closed-loop hold or a recording of another coil can fit with tiny uncertainties
        raise RecordingError(f"sweep fit gives R = {r_ohm:.3g} ohm where the config says "
                             f"{coil.resistance_ohm:.3g} ohm: this is not a current chirp through this coil")
    rel = np.abs(sigma / values)
    if np.any(rel > MAX_RELATIVE_SIGMA):
        raise RecordingError(f"too little excitation for the sweep test ({f_lo:.3g}-{f_hi:.3g} Hz): the impedance "
                             "does not determine R, L, alpha, k and c (1-sigma "
                             f"{', '.join(f'{100 * r:.2g} %' for r in rel)}); sweep wider across the resonance")
    ratio = float(np.sqrt(np.mean(res ** 2))) / max(_expected_residual_v(v, i, dt, r_ohm, l_h), 1e-12)
    if ratio > 2:
        # a good-looking fit (R^2 near 1) can still be wrong when the model misses something;
        # on the Table 1 stage, the back-EMF's push on the current loop (docs/commissioning.md)
        raise RecordingError(f"the sweep's coil model leaves {ratio:.2g} times the residual the converters' noise "
                             "explains, so its alpha, k, c cannot be trusted (a current loop disturbed by a large "
                             "back-EMF, see docs/commissioning.md); use the step test with an encoder")
    fitted = v - res
    result.coil = {"resistance_ohm": r_ohm, "inductance_h": l_h, "force_constant_n_per_a": alpha}
    result.stage = {"stiffness_n_per_m": k, "damping_n_s_per_m": c, "mass_kg": m}
    result.from_config = ["stage.mass_kg (given with --mass-kg, weighed)"]
    result.uncertainty = {"coil": {"resistance_ohm": float(sigma[0]), "inductance_h": float(sigma[1]),
                                   "force_constant_n_per_a": float(sigma[2])},
                          "stage": {"stiffness_n_per_m": float(sigma[3]), "damping_n_s_per_m": float(sigma[4])}}
    result.quality = {"nrmse": _nrmse(v, fitted), "r_squared": _r_squared(v, fitted),
                      "residual_rms_v": float(np.sqrt(np.mean(res ** 2))), "residual_over_noise": ratio}
    result.details.update({"band_hz": [f_lo, f_hi], "natural_frequency_hz": fn,
                           "damping_ratio": c / (2 * math.sqrt(k * m)),
                           "alpha2_over_m": float(p[3]), "k_over_m": math.exp(p[4]), "c_over_m": math.exp(p[5]),
                           "voltage_offset_v": float(p[2]),
                           "impedance": "Z(jw) = R + jwL + jw alpha^2 / (k - m w^2 + jwc)"})
    result.notes.append("the mass is taken as given; alpha, k and c scale with it (alpha as its square root)")
    return result


# -- recordings and live excitation -------------------------------------------------------------

def from_recording(rec, axis: str | None, test: str, axis_cfg: AxisConfig, mass_kg: float | None = None) -> Result:
    """Run ``test`` on a :class:`vcmd.recording.Recording` for ``axis`` (columns found by base name)."""
    from .recording import require_finite

    if test not in TESTS:
        raise RecordingError(f"unknown test {test!r}; tests: {', '.join(TESTS)}")
    col_axis = rec.select_axis(axis)
    _, dt = rec.time_axis()
    names = {"electrical": ("v", "i"), "step": ("i", "x"), "sweep": ("v", "i")}[test]
    cols = {}
    for name in names:
        cols[name] = rec.find(name, col_axis)
        require_finite(rec, name, cols[name])
    u = rec.find("u", col_axis, required=False)
    enabled = rec.find("enabled", col_axis, required=False)
    if enabled is not None and np.any(enabled > 0.5):
        on = enabled > 0.5
        first = int(np.argmax(on))
        last = len(on) - int(np.argmax(on[::-1]))
        if not np.all(on[first:last]):
            last = first + int(np.argmax(~on[first:]))
        keep = slice(first, last)
    else:
        keep = slice(None)
    cols = {k: v[keep] for k, v in cols.items()}
    if u is not None:
        u = u[keep]
        if not np.all(np.isfinite(u)):
            u = None
    n = len(next(iter(cols.values())))
    if n < 100:
        raise RecordingError(f"{rec.path}: only {n} usable rows for the {test} test (needs 100)")
    for name in ("v", "i"):               # converters clip; an encoder at rest legitimately repeats
        if name in cols:
            check_not_clipped(name, cols[name], f"{rec.path}: ")
    coil, stage = axis_cfg.coil, axis_cfg.stage
    if test == "electrical":
        return electrical(cols["v"], cols["i"], dt, coil, stage, u)
    if test == "step":
        return step(cols["x"], cols["i"], dt, coil, stage)
    if mass_kg is None:
        raise RecordingError("the sweep test needs the weighed moving mass: give --mass-kg")
    return sweep(cols["v"], cols["i"], dt, coil, stage, mass_kg, u)


@dataclass(frozen=True)
class Excitation:
    """An open-loop current for ``Controller.set_excitation``, and how long to record it."""

    current: Callable[[float], float]
    duration_s: float
    description: str


def _max_compliance_m_per_a(coil: CoilConfig, stage: StageConfig, f_lo: float, f_hi: float) -> float:
    w = 2 * math.pi * np.geomspace(max(f_lo, 1e-3), f_hi, 4000)
    wn = stage.natural_frequency_rad_s
    if f_lo <= wn / (2 * math.pi) <= f_hi:
        w = np.append(w, wn)
    g = coil.force_constant_n_per_a / np.abs(stage.stiffness_n_per_m - stage.mass_kg * w ** 2
                                             + 1j * w * stage.damping_n_s_per_m)
    return float(np.max(g))


def plan_excitation(test: str, axis_cfg: AxisConfig, rate_hz: float) -> Excitation:
    """The excitation for a live test, sized from the config so the stage stays inside its limits.

    Amplitudes keep the *configured* stage's largest excursion under 30 % of the tighter
    position limit and the current under a fraction of ``limits.current_a``.
    """
    coil, stage, lim = axis_cfg.coil, axis_cfg.stage, axis_cfg.limits
    x_room = 0.3 * min(abs(lim.position_m[0]), abs(lim.position_m[1]))
    alpha, k = coil.force_constant_n_per_a, stage.stiffness_n_per_m
    wn, zeta = stage.natural_frequency_rad_s, stage.damping_ratio
    fn = wn / (2 * math.pi)
    slow_tau = 1.0 / (wn * (zeta - math.sqrt(zeta * zeta - 1))) if zeta >= 1 else 1.0 / (zeta * wn)
    if test == "electrical":
        amp = min(0.15 * lim.current_a, x_room * k / alpha)
        if zeta < 1:
            # above the resonance the stage hardly moves: a fast square wave keeps it at rest
            freq = min(max(10 * fn, 20.0), 50.0, rate_hz / 100)
        else:
            # an overdamped stage creeps: make each plateau ten slow time constants long
            freq = 1.0 / (2 * max(10 * slow_tau, 0.02))
        period = 1.0 / freq
        duration = max(1.0, 6 * period)

        def current(t, amp=amp, period=period):
            # a quarter plateau first: no net impulse, so the stage is not set ringing
            phase = (t / period + 0.25) % 1.0
            return amp if phase < 0.5 else -amp
        return Excitation(current, duration, f"current square wave +-{amp:.3g} A at {freq:.3g} Hz")
    if test == "step":
        amp = min(0.5 * lim.current_a, x_room * k / alpha)
        hold = (min(max(1.5 * slow_tau, 4 * 2 * math.pi / wn), 30.0) if zeta < 1
                else max(10 * slow_tau, 0.5))
        at = 0.1

        def current(t, amp=amp, at=at):
            return amp if t >= at else 0.0
        return Excitation(current, at + hold, f"current step of {amp:.3g} A at {at:g} s")
    if test == "sweep":
        if zeta < 1:
            f_lo, f_hi = fn / 4, 8 * fn
            tail = min(1.5 * slow_tau, 10.0)
        else:
            fk = k / stage.damping_n_s_per_m / (2 * math.pi)
            fc = stage.damping_n_s_per_m / stage.mass_kg / (2 * math.pi)
            f_lo, f_hi = min(fk, fn) / 3, max(fc, fn) * 2
            tail = 0.2
        f_lo, f_hi = max(f_lo, 0.1), min(f_hi, 1000.0, rate_hz / 10)
        amp = min(0.25 * lim.current_a, x_room / _max_compliance_m_per_a(coil, stage, f_lo, f_hi))
        sweep_s = 20.0
        rate = math.log(f_hi / f_lo) / sweep_s
        # first a short fast square wave: it shows the current loop, which L needs (module doc)
        burst = plan_excitation("electrical", axis_cfg, rate_hz)
        burst_s = min(0.2, burst.duration_s)

        def current(t, amp=amp, f_lo=f_lo, rate=rate, sweep_s=sweep_s, burst=burst.current, burst_s=burst_s):
            if t < burst_s:
                return burst(t)
            t -= burst_s + 0.05
            if t >= sweep_s or t < 0:
                return 0.0
            taper = min(1.0, t / 0.5, (sweep_s - t) / 0.5)
            return amp * taper * math.sin(2 * math.pi * f_lo * (math.exp(rate * t) - 1) / rate)
        return Excitation(current, burst_s + 0.05 + sweep_s + tail,
                          f"{burst_s:g} s of {burst.description}, then a current log chirp {amp:.3g} A, "
                          f"{f_lo:.3g}-{f_hi:.3g} Hz over {sweep_s:g} s")
    raise RecordingError(f"unknown test {test!r}; tests: {', '.join(TESTS)}")
