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
``nonlinear``
    The sweep at several DC deflections: alpha(x) and k(x) as polynomials
    (``axes.<name>.nonlinear``), positions integrated from dx/dI = alpha/k.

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

The package, one job a module:

=======================  ==============================================================
:mod:`.excitation`       the live excitations (``plan_excitation``, ``TESTS``): numpy only,
                         the one part the daemon imports at start-up
:mod:`.fit`              what the fits share: ``Result``, noise and clipping checks, the
                         current-loop and stage models, the uncertainty arithmetic
:mod:`.electrical_fit`   ``electrical``: R and L
:mod:`.step_fit`         ``step``: the step/encoder fit
:mod:`.sweep_fit`        ``sweep``: the chirp impedance fit
:mod:`.nonlinear_fit`    ``nonlinear``: alpha(x) and k(x) from chirps at several DC levels
:mod:`.recordings`       ``from_recording``: a test run on a recording
=======================  ==============================================================

(The YAML result file is written by :mod:`vcmd.cli.cmd_identify`.) ``from vcmd import
identify`` keeps working: each public name is imported from its module on first use, so
importing the package costs nothing and the daemon's ``vcmd.identify.excitation`` loads
no scipy.
"""

from __future__ import annotations

import importlib

from ..errors import RecordingError  # noqa: F401  (what every fit raises; part of the old module's API)

#: public name -> the module that defines it
_WHERE = {
    "TESTS": "excitation", "Excitation": "excitation", "plan_excitation": "excitation",
    "CLIP_RUN": "fit", "MAX_RELATIVE_SIGMA": "fit", "Result": "fit", "noise_sigma": "fit",
    "check_not_clipped": "fit", "second_order": "fit", "CurrentLoop": "fit", "current_loop": "fit",
    "electrical": "electrical_fit",
    "log_decrement_estimate": "step_fit", "step": "step_fit",
    "excited_band": "sweep_fit", "sweep": "sweep_fit",
    "nonlinear": "nonlinear_fit", "find_levels": "nonlinear_fit",
    "from_recording": "recordings",
}

__all__ = ["RecordingError", *_WHERE]


def __getattr__(name: str):
    try:
        module = _WHERE[name]
    except KeyError:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}") from None
    value = getattr(importlib.import_module(f".{module}", __name__), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_WHERE))
