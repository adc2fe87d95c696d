"""Reference trajectories, and the short specs that name them.

A spec is ``NAME[:key=value,...]`` with units on the values::

    circle:diameter=2mm,frequency=0.15Hz
    lissajous:amplitude=1mm,fx=5Hz,fy=4Hz
    zigzag:amplitude=1mm,fx=0.15Hz,fy=0.75Hz
    sine:axis=x,amplitude=2.5mm,frequency=1Hz

Every pattern gives position, velocity and acceleration (the feedforward
needs all three) and is centred on position zero unless told otherwise.
Each starts *smoothly from where the stage is*: over ``ramp`` seconds the
reference blends from the start position into the pattern with a quintic
weight w (w, w', w'' all zero at the start), so there is no jump in
position, velocity or acceleration::

    r = p0 + w (f - p0),  r' = w' (f - p0) + w f',  r'' = w'' (f - p0) + 2 w' f' + w f''

Axes a pattern does not use hold their start position.
"""

from __future__ import annotations

import difflib
import math
from dataclasses import dataclass
from typing import Callable, Sequence

from .errors import SpecError
from .kernel import layout as K
from .units import parse_quantity

TAU = 2.0 * math.pi

Shape = Callable[[float], tuple[float, float, float]]


def smoothstep(s: float) -> tuple[float, float, float]:
    """Quintic 0 -> 1 on s in [0, 1], with its first two derivatives (per unit s)."""
    if s <= 0.0:
        return 0.0, 0.0, 0.0
    if s >= 1.0:
        return 1.0, 0.0, 0.0
    s2 = s * s
    return (s2 * s * (10.0 - 15.0 * s + 6.0 * s2),
            30.0 * s2 * (1.0 - 2.0 * s + s2),
            60.0 * s * (1.0 - 3.0 * s + 2.0 * s2))


#: the largest first, second and third derivatives of :func:`smoothstep` on [0, 1] (at s = 1/2,
#: s = 1/2 -+ sqrt(3)/6, and s = 0 and 1)
SMOOTH_W1_MAX = 1.875
SMOOTH_W2_MAX = 10.0 / math.sqrt(3.0)
SMOOTH_W3_MAX = 60.0


@dataclass(frozen=True)
class ShapeBounds:
    """What a shape can reach over its whole time, for the scan check (vcmd.scan_check).

    ``low``/``high`` bound the position [m], ``v_max``/``a_max`` the speed and acceleration,
    from the shape's own parameters, never from samples: a sampled check misses whatever
    happens between its samples (a 999.5 Hz sine sampled at 2 kHz looks like a slow one).
    ``sine`` = (amplitude, angular frequency, offset) for a pure sinusoid, whose feedforward
    current has an exact maximum. ``f_max_hz`` is the fastest content the shape has (a corner
    or an edge is faster than its period): what the loop rate must follow. ``j_max`` bounds the
    jerk wherever the acceleration is continuous (a triangle's is piecewise constant: 0), and
    ``span_s`` is a time over which the shape shows every value it will ever take (a period, or
    the time to its final value), for a check that samples it.
    """

    low: float
    high: float
    v_max: float
    a_max: float
    f_max_hz: float
    j_max: float = 0.0
    span_s: float = 0.0
    sine: tuple[float, float, float] | None = None


def _bounded(shape: "Shape", bounds: ShapeBounds) -> "Shape":
    shape.bounds = bounds
    return shape


def bounds_of(shape: "Shape") -> ShapeBounds | None:
    return getattr(shape, "bounds", None)


def _compiled(shape: "Shape", kind: int, *params: float) -> "Shape":
    """Tag ``shape`` with the kind and parameters the compiled tick evaluates it from
    (:func:`vcmd.kernel.trajectory.shape_at`); an untagged shape is evaluated in Python."""
    shape.kernel = (kind, tuple(float(p) for p in params))
    return shape


def kernel_form(shape: "Shape") -> tuple[int, tuple[float, ...]] | None:
    return getattr(shape, "kernel", None)


def _triangle_unit(corner: float, shift: float = 0.0):
    """The unit triangle with ``corner``, its phase moved by ``shift`` cycles."""
    unit = (lambda ph: _triangle(ph + shift, corner)) if shift else (lambda ph: _triangle(ph, corner))
    unit.kernel_unit = (K.SHAPE_TRIANGLE, shift, corner)
    return unit


def _square_unit(edge: float):
    unit = lambda ph: _square(ph, edge)          # noqa: E731
    unit.kernel_unit = (K.SHAPE_SQUARE, edge, edge ** 2)
    return unit


# -- unit shapes: f(phase in cycles) with derivatives per cycle, amplitude 1 ------------------

def _sine(ph: float) -> tuple[float, float, float]:
    """The unit sine. periodic() does not call it: it builds sines with _sinusoid (the same
    floats, in one function); this names the shape and says what _sinusoid computes."""
    a = TAU * ph
    s = math.sin(a)
    return s, TAU * math.cos(a), -TAU * TAU * s


def _triangle(ph: float, corner: float) -> tuple[float, float, float]:
    """Triangle, -1..1, starting at 0 going up; corners rounded over ``corner`` cycles.

    Each corner is a parabola joining the two slopes (+-4 per cycle), so the
    velocity is continuous and the acceleration finite (the feedforward needs it).
    """
    ph = (ph + 0.25) % 1.0                      # now 0 at the bottom corner
    h = corner / 2.0
    g = 1.0 / (1.0 - corner)                    # rounding takes `corner` off the peak: put it back
    for c_at, sign in ((0.0, 1.0), (0.5, -1.0), (1.0, 1.0)):
        d = ph - c_at
        if -h < d < h:
            acc = sign * 4.0 / h
            return g * (-sign + sign * 2.0 * h + 0.5 * acc * d * d), g * acc * d, g * acc
    if ph < 0.5:
        return g * (-1.0 + 4.0 * ph), 4.0 * g, 0.0
    return g * (1.0 - 4.0 * (ph - 0.5)), -4.0 * g, 0.0


def _square(ph: float, edge: float) -> tuple[float, float, float]:
    """Square, -1..1, rising at phase 0; edges are quintic over ``edge`` cycles."""
    ph = ph % 1.0
    for at, up in ((0.0, True), (0.5, False), (1.0, True)):
        d = ph - at + edge / 2.0
        if 0.0 <= d <= edge:
            w, w1, w2 = smoothstep(d / edge)
            sign = 1.0 if up else -1.0
            return -sign + 2.0 * sign * w, 2.0 * sign * w1 / edge, 2.0 * sign * w2 / edge ** 2
    return (1.0, 0.0, 0.0) if ph < 0.5 else (-1.0, 0.0, 0.0)


def periodic(unit: Callable[[float], tuple[float, float, float]], amplitude: float, frequency: float,
             phase_rad: float = 0.0, offset: float = 0.0) -> Shape:
    if unit is _sine:
        return _sinusoid(amplitude, frequency, phase_rad, offset)
    phase = phase_rad / TAU
    af = amplitude * frequency
    aff = af * frequency

    def shape(t: float) -> tuple[float, float, float]:
        p, v, a = unit(frequency * t + phase)
        return offset + amplitude * p, af * v, aff * a
    tag = getattr(unit, "kernel_unit", None)
    if tag is not None:
        _compiled(shape, tag[0], amplitude, frequency, phase, offset, af, aff, tag[1], tag[2])
    return shape


def _sinusoid(amplitude: float, frequency: float, phase_rad: float, offset: float) -> Shape:
    """``periodic(_sine, ...)`` in one function, for the shape most scans are made of.

    The same operations in the same order as the general form, so the same floats: only
    constants are computed once (float products do not reassociate, so none is merged).
    """
    phase = phase_rad / TAU
    af = amplitude * frequency
    aff = af * frequency
    tau2 = -TAU * TAU
    sin, cos = math.sin, math.cos

    def shape(t: float) -> tuple[float, float, float]:
        a = TAU * (frequency * t + phase)
        s = sin(a)
        return offset + amplitude * s, af * (TAU * cos(a)), aff * (tau2 * s)
    return _compiled(shape, K.SHAPE_SINE, amplitude, frequency, phase, offset, af, aff)


def constant(value: float) -> Shape:
    return _compiled(_bounded(lambda t: (value, 0.0, 0.0), ShapeBounds(value, value, 0.0, 0.0, 0.0)),
                     K.SHAPE_CONST, value)


@dataclass
class AxisTrajectory:
    """One axis's reference from the start time on: ``at(t) -> (r, r', r'')``."""

    shape: Shape
    start_time: float
    start_position: float
    ramp_s: float

    def kernel_params(self) -> tuple[float, ...] | None:
        """``TR_KIND, TR_START, TR_P0, TR_RAMP, TR_PARAMS...`` for the compiled tick, or None
        when the shape is evaluated in Python (built at run time from other shapes)."""
        form = kernel_form(self.shape)
        if form is None:
            return None
        kind, params = form
        return (float(kind), float(self.start_time), float(self.start_position), float(self.ramp_s)) + params

    def at(self, t: float) -> tuple[float, float, float]:
        tau = t - self.start_time
        f, fd, fdd = self.shape(tau)
        ramp = self.ramp_s
        if tau >= ramp:
            return f, fd, fdd
        w, w1, w2 = smoothstep(tau / ramp)
        w1 /= ramp
        w2 /= ramp * ramp
        gap = f - self.start_position
        return (self.start_position + w * gap,
                w1 * gap + w * fd,
                w2 * gap + 2.0 * w1 * fd + w * fdd)


@dataclass
class Scan:
    """A parsed spec: a shape per moving axis, a ramp-in time and a natural duration."""

    spec: str
    shapes: dict[str, Shape]
    ramp_s: float
    duration_s: float

    def start(self, t0: float, positions: dict[str, float]) -> dict[str, AxisTrajectory]:
        """Trajectories for every axis, starting at ``t0`` from ``positions``."""
        out = {}
        for axis, p0 in positions.items():
            shape = self.shapes.get(axis) or constant(p0)
            out[axis] = AxisTrajectory(shape, t0, p0, self.ramp_s)
        return out


# -- the spec language ------------------------------------------------------------------------

@dataclass(frozen=True)
class _Key:
    dimension: str          # a units.py dimension, or "axis" / "axes" / "choice"
    default: object = None  # None: required
    positive: bool = False


#: the smallest and largest magnitude a number in a spec may have (SI), 0 aside. The shapes'
#: formulas take cubes, and products of a few parameters, which stay well inside a float's
#: range this way; past it they did not: a raster at 5e-324 Hz has a half period of
#: 0.5 / 5e-324 = inf and drove r = 0 * inf = nan, hold:ramp=5e-324s an r'' of 0 / 0 (5e-324
#: squared is 0), step:rise=1e-300s divided by zero in the check itself
SPEC_MIN, SPEC_MAX = 1e-30, 1e30
_COMMON = {"ramp": _Key("time", -1.0), "duration": _Key("time", -1.0)}
_PERIODIC_1D = {"axis": _Key("axis", ""), "amplitude": _Key("length"), "frequency": _Key("frequency", positive=True),
                "phase": _Key("angle", 0.0), "offset": _Key("length", 0.0)}
_PATTERNS: dict[str, dict[str, _Key]] = {
    "hold": {"axis": _Key("axis", ""), "position": _Key("length", math.nan), "duration": _Key("time", 1.0)},
    "step": {"axis": _Key("axis", ""), "amplitude": _Key("length"), "at": _Key("time", 0.5),
             "rise": _Key("time", 0.1, positive=True), "offset": _Key("length", 0.0)},
    "sine": dict(_PERIODIC_1D),
    "triangle": {**_PERIODIC_1D, "corner": _Key("number", 0.05, positive=True)},
    "square": {**_PERIODIC_1D, "edge": _Key("number", 0.05, positive=True)},
    "circle": {"axes": _Key("axes", ""), "diameter": _Key("length", positive=True),
               "frequency": _Key("frequency", positive=True), "direction": _Key("choice", "ccw"),
               "cx": _Key("length", 0.0), "cy": _Key("length", 0.0)},
    "lissajous": {"axes": _Key("axes", ""), "amplitude": _Key("length", math.nan),
                  "ax": _Key("length", math.nan), "ay": _Key("length", math.nan),
                  "fx": _Key("frequency", positive=True), "fy": _Key("frequency", positive=True),
                  "phase": _Key("angle", math.pi / 2)},
    "zigzag": {"axes": _Key("axes", ""), "amplitude": _Key("length", math.nan),
               "ax": _Key("length", math.nan), "ay": _Key("length", math.nan),
               "fx": _Key("frequency", positive=True), "fy": _Key("frequency", positive=True),
               "corner": _Key("number", 0.05, positive=True)},
    "raster": {"axes": _Key("axes", ""), "width": _Key("length", positive=True),
               "height": _Key("length", positive=True), "lines": _Key("number", 10.0, positive=True),
               "frequency": _Key("frequency", positive=True), "turn": _Key("number", 0.1, positive=True)},
}
PATTERNS = tuple(_PATTERNS)


def _split(spec: str) -> tuple[str, dict[str, str]]:
    if not isinstance(spec, str) or not spec.strip():
        raise SpecError("empty trajectory spec; try for example circle:diameter=2mm,frequency=0.15Hz")
    name, _, rest = spec.strip().partition(":")
    name = name.strip().lower()
    params: dict[str, str] = {}
    if rest.strip():
        for item in rest.split(","):
            key, eq, value = item.partition("=")
            key = key.strip()
            if not eq or not key or not value.strip():
                raise SpecError(f"{spec!r}: {item.strip()!r} is not key=value")
            if key in params:
                raise SpecError(f"{spec!r}: {key!r} given twice")
            params[key] = value.strip()
    return name, params


def parse_scan(spec: str, axes: Sequence[str]) -> Scan:
    """Parse ``spec`` for a machine with ``axes``; raise :class:`SpecError` saying what is wrong."""
    name, raw = _split(spec)
    if name not in _PATTERNS:
        close = difflib.get_close_matches(name, PATTERNS, n=1)
        hint = f" (did you mean {close[0]!r}?)" if close else ""
        raise SpecError(f"unknown trajectory {name!r}{hint}; known: {', '.join(PATTERNS)}")
    keys = {**_COMMON, **_PATTERNS[name]}
    values: dict[str, object] = {}
    for key, text in raw.items():
        if key not in keys:
            close = difflib.get_close_matches(key, list(keys), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise SpecError(f"{name}: unknown parameter {key!r}{hint}; parameters: {', '.join(keys)}")
        k = keys[key]
        if k.dimension == "axis":
            if text not in axes:
                raise SpecError(f"{name}: axis={text!r} is not an axis of this config ({', '.join(axes)})")
            values[key] = text
        elif k.dimension == "axes":
            parts = text.split("/")
            if len(parts) != 2 or any(p not in axes for p in parts) or parts[0] == parts[1]:
                raise SpecError(f"{name}: axes={text!r} must name two different axes as A/B "
                                f"(axes: {', '.join(axes)})")
            values[key] = parts
        elif k.dimension == "choice":
            if text not in ("cw", "ccw"):
                raise SpecError(f"{name}: direction={text!r} must be cw or ccw")
            values[key] = text
        else:
            value = parse_quantity(text, k.dimension, name=f"{name}: {key}")
            if value != 0.0 and not SPEC_MIN <= abs(value) <= SPEC_MAX:
                raise SpecError(f"{name}: {key}={text!r} is out of range: a value other than 0 must be "
                                f"between {SPEC_MIN:g} and {SPEC_MAX:g} in SI units")
            if k.positive and not value > 0:
                raise SpecError(f"{name}: {key}={text!r} must be > 0")
            values[key] = value
    for key, k in keys.items():
        if key not in values:
            if k.default is None:
                raise SpecError(f"{name}: missing parameter {key!r} ({k.dimension})")
            values[key] = k.default
    try:
        return _build(name, values, list(axes), spec)
    except ArithmeticError as err:
        # parameters each in range, but a product or quotient of them is not: the spec's fault
        what = "a division by zero" if isinstance(err, ZeroDivisionError) else "an overflow"
        raise SpecError(f"{name}: the parameters are out of range ({what} computing the path)") from None


def _axis1(values, axes, name) -> str:
    axis = values["axis"] or axes[0]
    return axis


def _axes2(values, axes, name) -> list[str]:
    if values["axes"]:
        return values["axes"]
    if len(axes) < 2:
        raise SpecError(f"{name} needs two axes; this config has only {', '.join(axes)}")
    return axes[:2]


def _amplitudes(values, name) -> tuple[float, float]:
    ax = values["ax"] if not math.isnan(values["ax"]) else values["amplitude"]
    ay = values["ay"] if not math.isnan(values["ay"]) else values["amplitude"]
    if math.isnan(ax) or math.isnan(ay):
        raise SpecError(f"{name}: give amplitude (or ax and ay)")
    return ax, ay


def _sine_bounds(amplitude: float, frequency: float, offset: float) -> ShapeBounds:
    a, w = abs(amplitude), TAU * frequency
    return ShapeBounds(offset - a, offset + a, a * w, a * w * w, frequency, j_max=a * w ** 3,
                       span_s=1.0 / frequency, sine=(a, w, offset))


def _triangle_bounds(amplitude: float, frequency: float, corner: float, offset: float = 0.0) -> ShapeBounds:
    """_triangle's peak is exactly 1 (its gain g puts back what the rounding takes off); its
    slopes are +-4 g per cycle, and its corners parabolas of curvature 4 g / (corner / 2)."""
    a, g, h = abs(amplitude), 1.0 / (1.0 - corner), corner / 2.0
    return ShapeBounds(offset - a, offset + a, a * 4.0 * g * frequency, a * 4.0 * g / h * frequency ** 2,
                       frequency / corner, span_s=1.0 / frequency)


def _square_bounds(amplitude: float, frequency: float, edge: float, offset: float) -> ShapeBounds:
    """Quintic edges of ``edge`` cycles between -1 and 1."""
    a = abs(amplitude)
    return ShapeBounds(offset - a, offset + a, 2.0 * a * SMOOTH_W1_MAX * frequency / edge,
                       2.0 * a * SMOOTH_W2_MAX * (frequency / edge) ** 2, frequency / edge,
                       j_max=2.0 * a * SMOOTH_W3_MAX * (frequency / edge) ** 3, span_s=1.0 / frequency)


def _step_bounds(amplitude: float, at: float, rise: float, offset: float) -> ShapeBounds:
    a = abs(amplitude)
    return ShapeBounds(min(offset, offset + amplitude), max(offset, offset + amplitude),
                       a * SMOOTH_W1_MAX / rise, a * SMOOTH_W2_MAX / rise ** 2, 1.0 / rise,
                       j_max=a * SMOOTH_W3_MAX / rise ** 3, span_s=max(at, 0.0) + rise)


def _build(name: str, v: dict, axes: list[str], spec: str) -> Scan:
    shapes: dict[str, Shape] = {}
    slowest = 1.0
    if name == "hold":
        if not math.isnan(v["position"]):
            shapes[_axis1(v, axes, name)] = constant(v["position"])
        natural = v["duration"]
    elif name == "step":
        axis = _axis1(v, axes, name)
        amp, at, rise, off = v["amplitude"], v["at"], v["rise"], v["offset"]

        def step_shape(t, amp=amp, at=at, rise=rise, off=off):
            w, w1, w2 = smoothstep((t - at) / rise)
            return off + amp * w, amp * w1 / rise, amp * w2 / rise ** 2
        _compiled(step_shape, K.SHAPE_STEP, amp, at, rise, off, rise ** 2)
        shapes[axis] = _bounded(step_shape, _step_bounds(amp, at, rise, off))
        natural = at + rise + 1.0
    elif name in ("sine", "triangle", "square"):
        axis = _axis1(v, axes, name)
        amp, f, off = v["amplitude"], v["frequency"], v["offset"]
        if name == "sine":
            unit, bounds = _sine, _sine_bounds(amp, f, off)
        elif name == "triangle":
            c = min(v["corner"], 0.5)
            unit, bounds = _triangle_unit(c), _triangle_bounds(amp, f, c, off)
        else:
            e = min(v["edge"], 0.5)
            unit, bounds = _square_unit(e), _square_bounds(amp, f, e, off)
        shapes[axis] = _bounded(periodic(unit, amp, f, v["phase"], off), bounds)
        slowest = 1.0 / f
        natural = None
    elif name == "circle":
        ax, ay = _axes2(v, axes, name)
        r, f = v["diameter"] / 2.0, v["frequency"]
        sign = -1.0 if v["direction"] == "cw" else 1.0
        shapes[ax] = _bounded(periodic(_sine, r, f, math.pi / 2, v["cx"]), _sine_bounds(r, f, v["cx"]))  # r cos
        shapes[ay] = _bounded(periodic(_sine, sign * r, f, 0.0, v["cy"]), _sine_bounds(r, f, v["cy"]))  # +-r sin
        slowest = 1.0 / f
        natural = None
    elif name == "lissajous":
        a, b = _axes2(v, axes, name)
        amp_x, amp_y = _amplitudes(v, name)
        shapes[a] = _bounded(periodic(_sine, amp_x, v["fx"], v["phase"]), _sine_bounds(amp_x, v["fx"], 0.0))
        shapes[b] = _bounded(periodic(_sine, amp_y, v["fy"], 0.0), _sine_bounds(amp_y, v["fy"], 0.0))
        slowest = _common_period(v["fx"], v["fy"])
        natural = None
    elif name == "zigzag":
        a, b = _axes2(v, axes, name)
        amp_x, amp_y = _amplitudes(v, name)
        c = min(v["corner"], 0.5)
        shapes[a] = _bounded(periodic(_triangle_unit(c), amp_x, v["fx"]),
                             _triangle_bounds(amp_x, v["fx"], c))
        shapes[b] = _bounded(periodic(_triangle_unit(c), amp_y, v["fy"]),
                             _triangle_bounds(amp_y, v["fy"], c))
        slowest = 1.0 / min(v["fx"], v["fy"])
        natural = None
    else:  # raster
        a, b = _axes2(v, axes, name)
        lines = int(round(v["lines"]))
        if lines < 2:
            raise SpecError("raster: lines must be 2 or more")
        f = v["frequency"]
        turn = min(v["turn"], 0.5)
        shapes[a] = _bounded(periodic(_triangle_unit(0.05, -0.25), v["width"] / 2.0, f),
                             _triangle_bounds(v["width"] / 2.0, f, 0.05))
        shapes[b] = _raster_lines(v["height"], lines, f, turn)
        slowest = (lines - 1) / f
        natural = None
    ramp = v["ramp"] if v["ramp"] >= 0 else min(1.0, max(0.2, slowest))
    if name == "step" and v["ramp"] < 0:
        ramp = min(ramp, v["at"])            # the blend-in must be over before the step starts
    if natural is None:
        natural = ramp + slowest
    duration = v["duration"] if v["duration"] > 0 else natural
    return Scan(spec=spec, shapes=shapes, ramp_s=ramp, duration_s=duration)


def _common_period(fx: float, fy: float) -> float:
    """The time after which a Lissajous figure repeats (capped for incommensurate ratios)."""
    for n in range(1, 101):
        m = n * fy / fx
        if abs(m - round(m)) < 1e-9 and round(m) > 0:
            return n / fx
    return 10.0 / min(fx, fy)


def _raster_lines(height: float, lines: int, f: float, turn: float) -> Shape:
    """Y steps one line per half period of X, bouncing between the first and last line."""
    pitch = height / (lines - 1)
    half = 0.5 / f
    tt = turn * half
    bounds = ShapeBounds(-height / 2, height / 2, pitch * SMOOTH_W1_MAX / tt, pitch * SMOOTH_W2_MAX / tt ** 2,
                         1.0 / tt, j_max=pitch * SMOOTH_W3_MAX / tt ** 3, span_s=2.0 * (lines - 1) * half)

    def shape(t: float) -> tuple[float, float, float]:
        k = t / half
        n = math.floor(k)
        frac = (k - n) * half
        cycle = 2 * (lines - 1)

        def line_y(idx: int) -> float:
            idx %= cycle
            return -height / 2 + pitch * (idx if idx < lines else cycle - idx)
        y0 = line_y(n)
        if frac < half - tt / 2 or n < 0:
            if frac < tt / 2 and n > 0:
                prev = line_y(n - 1)
                w, w1, w2 = smoothstep(0.5 + frac / tt)
                return prev + (y0 - prev) * w, (y0 - prev) * w1 / tt, (y0 - prev) * w2 / tt ** 2
            return y0, 0.0, 0.0
        nxt = line_y(n + 1)
        w, w1, w2 = smoothstep((frac - (half - tt / 2)) / tt)
        return y0 + (nxt - y0) * w, (nxt - y0) * w1 / tt, (nxt - y0) * w2 / tt ** 2
    return _compiled(_bounded(shape, bounds), K.SHAPE_RASTER, height, lines, half, tt, tt ** 2, pitch)
