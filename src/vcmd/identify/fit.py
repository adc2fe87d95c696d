"""What the three fits share: the result, noise and clipping checks, the current-loop and stage models, and
the uncertainty arithmetic (the why is in :mod:`vcmd.identify`'s docstring)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable

import numpy as np
from scipy import signal
from scipy.optimize import least_squares

from .. import model
from ..errors import RecordingError


#: a run of at least this many identical samples at a column's extreme is a clipped converter
CLIP_RUN = 20
#: an identified value whose 1-sigma is larger than this fraction is not identified at all
MAX_RELATIVE_SIGMA = 0.1


@dataclass
class Result:
    """What a test measured: pasteable ``coil``/``stage``/``amplifier`` sections and how far to
    trust them."""

    test: str
    coil: dict[str, float] | None = None
    stage: dict[str, float] | None = None
    #: the current's response to a command (vcmd.config.AmplifierConfig), where the test saw it
    amplifier: dict[str, float] | None = None
    #: alpha(x) and k(x) (vcmd.config.NonlinearConfig), from the nonlinear test
    nonlinear: dict[str, object] | None = None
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
    if hold == "zoh":
        ad, bd = model.discretise_zoh(a_m, b_m, dt)
        dd = np.zeros((1, 1))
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
    a_m, b_m = model.current_loop_matrices(w0, z0)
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
    result.amplifier = {"bandwidth_hz": loop.bandwidth_hz, "damping_ratio": loop.damping}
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
