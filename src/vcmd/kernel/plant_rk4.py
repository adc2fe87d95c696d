"""The nonlinear plant, one tick: the extended state integrated with fixed-step RK4 substeps.

A channel with a bench imperfection on (:mod:`vcmd.hal.plant`, "The nonlinear path") is no
longer linear time-invariant, so :func:`vcmd.kernel.plant.plant_step` hands its tick to
:func:`rk4_step`. The extended state is ``[x, x', i, z, w, i2, x2, x2']``: the stage, the coil
current, the current-loop integrator, the DAC filter, the eddy branch's current and the coil
body. The amplifier is the linear path's: the supply's clip is decided at the start of the
tick, and while clipped ``v`` is the rail and ``z`` holds. The inputs (command, force) are held
over the tick (the DAC's zero-order hold). Coil heating is the linear path's first-order model
(:func:`coil_heating`), the magnet a slower node that follows the coil's temperature.
"""

from __future__ import annotations

from . import kernel
from .layout import (PL_A_POLY, PL_ALPHA0, PL_C, PL_C2, PL_DT, PL_I, PL_I2, PL_K0, PL_K2, PL_K_POLY, PL_KI,
                     PL_KP, PL_L, PL_M2, PL_MAG_COUPLING, PL_MAG_TAU, PL_MAG_TC, PL_MAG_TEMP, PL_MASS,
                     PL_NSUB, PL_PAYLOAD, PL_PAYLOAD_N, PL_R2, PL_R2_L2, PL_R_COLD, PL_R_TH, PL_RES,
                     PL_STEPS, PL_SUPPLY, PL_TAU_TH, PL_TEMP, PL_TEMPCO, PL_HEATS, PL_V, PL_W, PL_WC, PL_X,
                     PL_X2, PL_XD, PL_XD2, PL_XREF_INV, PL_Z)
from .poly import poly_scale


@kernel
def coil_heating(pw, p, i_sq):
    """The coil's first-order thermal model over one tick (mean i^2 given); R follows it."""
    power = i_sq * pw[p + PL_RES]
    temp = pw[p + PL_TEMP]
    temp += (power * pw[p + PL_R_TH] - temp) * (pw[p + PL_DT] / pw[p + PL_TAU_TH])
    pw[p + PL_TEMP] = temp
    r_cold = pw[p + PL_R_COLD]
    res = r_cold * (1.0 + pw[p + PL_TEMPCO] * temp)
    pw[p + PL_RES] = res
    return res


@kernel
def derivatives(pw, p, x, xd, i, z, w, i2, x2, xd2, u, f, clipped, rail, alpha_t, res):
    """The extended state's time derivative.

    The flexure (``k(x) x``, ``c``) and the external force act on the stage; the coil force
    ``alpha(xc) i`` acts on the coil body, and the back-EMF is ``alpha(xc) xc'`` (the same
    ``alpha``, so the electrical power ``alpha xc' i`` is the mechanical one), where ``xc`` is the
    coil body's position with a parasitic mode and the stage's without.
    """
    xr = pw[p + PL_XREF_INV]
    spring = pw[p + PL_K0] * poly_scale(pw, p + PL_K_POLY, x * xr) * x
    m2 = pw[p + PL_M2]
    if m2 > 0.0:
        xc = x2
        vc = xd2
    else:
        xc = x
        vc = xd
    alpha = alpha_t * pw[p + PL_ALPHA0] * poly_scale(pw, p + PL_A_POLY, xc * xr)
    if clipped:
        v = rail
        dz = 0.0
    else:
        v = pw[p + PL_KP] * (w - i) + pw[p + PL_KI] * z
        dz = w - i
    di = (v - res * i - pw[p + PL_R2] * (i - i2) - alpha * vc) / pw[p + PL_L]
    di2 = pw[p + PL_R2_L2] * (i - i2)
    dw = pw[p + PL_WC] * (u - w)
    m1 = pw[p + PL_MASS]
    if m2 > 0.0:
        fs = pw[p + PL_K2] * (x2 - x) + pw[p + PL_C2] * (xd2 - xd)
        a1 = (f - spring - pw[p + PL_C] * xd + fs) / m1
        a2 = (alpha * i - fs) / m2
        dx2 = xd2
    else:
        a1 = (f + alpha * i - spring - pw[p + PL_C] * xd) / m1
        a2 = 0.0
        dx2 = 0.0
    return xd, a1, di, dz, dw, di2, dx2, a2


@kernel
def rk4_step(pw, p, i_cmd, force_n):
    """Advance the extended state one tick: the payload due now, ``PL_NSUB`` RK4 substeps,
    then the coil's and the magnet's temperatures and the coil voltage."""
    steps = pw[p + PL_STEPS]
    for j in range(int(pw[p + PL_PAYLOAD_N])):
        if pw[p + PL_PAYLOAD + 2 * j] == steps:
            pw[p + PL_MASS] += pw[p + PL_PAYLOAD + 2 * j + 1]
    x = pw[p + PL_X]
    xd = pw[p + PL_XD]
    i = pw[p + PL_I]
    z = pw[p + PL_Z]
    w = pw[p + PL_W]
    i2 = pw[p + PL_I2]
    x2 = pw[p + PL_X2]
    xd2 = pw[p + PL_XD2]
    i_start = i
    kp = pw[p + PL_KP]
    ki = pw[p + PL_KI]
    vs = pw[p + PL_SUPPLY]
    v0 = kp * (w - i) + ki * z
    clipped = not (-vs <= v0 <= vs)
    rail = vs if v0 > 0 else -vs
    alpha_t = 1.0 + pw[p + PL_MAG_TC] * pw[p + PL_MAG_TEMP]
    res = pw[p + PL_RES]
    n = int(pw[p + PL_NSUB])
    h = pw[p + PL_DT] / n
    h2 = 0.5 * h
    h6 = h / 6.0
    for _ in range(n):
        a0, a1, a2, a3, a4, a5, a6, a7 = derivatives(pw, p, x, xd, i, z, w, i2, x2, xd2, i_cmd, force_n,
                                                     clipped, rail, alpha_t, res)
        b0, b1, b2, b3, b4, b5, b6, b7 = derivatives(pw, p, x + h2 * a0, xd + h2 * a1, i + h2 * a2, z + h2 * a3,
                                                     w + h2 * a4, i2 + h2 * a5, x2 + h2 * a6, xd2 + h2 * a7,
                                                     i_cmd, force_n, clipped, rail, alpha_t, res)
        c0, c1, c2, c3, c4, c5, c6, c7 = derivatives(pw, p, x + h2 * b0, xd + h2 * b1, i + h2 * b2, z + h2 * b3,
                                                     w + h2 * b4, i2 + h2 * b5, x2 + h2 * b6, xd2 + h2 * b7,
                                                     i_cmd, force_n, clipped, rail, alpha_t, res)
        d0, d1, d2, d3, d4, d5, d6, d7 = derivatives(pw, p, x + h * c0, xd + h * c1, i + h * c2, z + h * c3,
                                                     w + h * c4, i2 + h * c5, x2 + h * c6, xd2 + h * c7,
                                                     i_cmd, force_n, clipped, rail, alpha_t, res)
        x += h6 * (a0 + 2.0 * b0 + 2.0 * c0 + d0)
        xd += h6 * (a1 + 2.0 * b1 + 2.0 * c1 + d1)
        i += h6 * (a2 + 2.0 * b2 + 2.0 * c2 + d2)
        z += h6 * (a3 + 2.0 * b3 + 2.0 * c3 + d3)
        w += h6 * (a4 + 2.0 * b4 + 2.0 * c4 + d4)
        i2 += h6 * (a5 + 2.0 * b5 + 2.0 * c5 + d5)
        x2 += h6 * (a6 + 2.0 * b6 + 2.0 * c6 + d6)
        xd2 += h6 * (a7 + 2.0 * b7 + 2.0 * c7 + d7)
    pw[p + PL_X] = x
    pw[p + PL_XD] = xd
    pw[p + PL_I] = i
    pw[p + PL_Z] = z
    pw[p + PL_W] = w
    pw[p + PL_I2] = i2
    pw[p + PL_X2] = x2
    pw[p + PL_XD2] = xd2
    if pw[p + PL_HEATS] != 0.0:
        temp = pw[p + PL_TEMP]                 # the coil's rise over the tick, before this update
        coil_heating(pw, p, 0.5 * (i_start * i_start + i * i))
        tm = pw[p + PL_MAG_TEMP]
        tm += (pw[p + PL_MAG_COUPLING] * temp - tm) * (pw[p + PL_DT] / pw[p + PL_MAG_TAU])
        pw[p + PL_MAG_TEMP] = tm
    v = kp * (w - i) + ki * z
    pw[p + PL_V] = vs if v > vs else (-vs if v < -vs else v)
