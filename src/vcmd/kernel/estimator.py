"""The estimators' per-tick steps (vcmd.estimators holds their design and their Python face).

Each function works on one axis block of a workspace ``ws`` at offset ``b``
(:mod:`.layout`); the arithmetic is that of the equations in
:mod:`vcmd.estimators.kalman` and :mod:`vcmd.estimators.backemf`, in the same order, so the
compiled and the plain-Python runs agree to the bit.
"""

from __future__ import annotations


from . import kernel
from .layout import (EST_ALPHA_X, EST_DR_RATE, EST_DR_RATE_MAX, EST_DR_RATE_RESET, EST_EXC_LAMBDA, EST_EXC_V2, EST_EXC_W, EST_EXC_W2_MIN,
                     EST_EXC_X2, EST_EXC_X2_MIN, EST_NL_ON,
                     EST_ACC_KK, EST_ACC_KR, EST_ACC_N, EST_ACC_RK, EST_ACC_RKW, EST_ACC_SR, EST_ACC_SS, EST_ALPHA,
                     EST_AMP_COEF, EST_AMP_CORR, EST_AMP_D, EST_AMP_DI, EST_AMP_I, EST_AMP_ON, EST_BLOCK, EST_BLOCK_S,
                     EST_CUSUM_DRIFT, EST_CUSUM_HI, EST_CUSUM_LIMIT, EST_CUSUM_LO, EST_DF_APPLIED, EST_DF_MAX,
                     EST_DF_PRIOR, EST_DK, EST_DK_APPLIED, EST_DK_BLEND, EST_DK_MAX,
                     EST_DK_BAD, EST_DK_LEARNING, EST_DK_MASS, EST_DK_PIN_S, EST_DK_PINNED, EST_DK_RATE, EST_DK_RATE_MAX, EST_DKE_KEEP, EST_DKE_KK, EST_DKE_KR, EST_DKE_LIMIT,
                     EST_DKE_STAT, EST_DKE_WARM, EST_STIFFNESS_STATE, EST_STEP_DROP, EST_STEP_LET_GO, EST_STEP_WAITED,
                     EST_STEP_WAIT_MAX, EST_STEP_WARM,
                     EST_DR, EST_DT, EST_E, EST_F, EST_FORCE_STEP_STATE, EST_HIST, EST_HIST_N,
                     EST_HIST_R, EST_HIST_W, EST_INNOVATION, EST_INV_SIGMA, EST_I_OFFSET, EST_I_PREV, EST_K0, EST_K1,
                     EST_K2, EST_K3, EST_K4, EST_KIND, EST_L, EST_MOTION_STATE, EST_MV_A, EST_MV_CC, EST_MV_COUNT,
                     EST_MV_EVERY, EST_MV_FRACTION, EST_MV_LAMBDA, EST_MV_M2_MIN, EST_MV_MC, EST_MV_MM, EST_MV_N, EST_MV_YC,
                     EST_MV_YM, EST_MV_YY, EST_MV_Z, EST_MV_Z1, EST_MV_Z2, EST_POSITION, EST_P_DK, EST_P_DK0, EST_P_DR, EST_P_DR0,
                     EST_Q_K, EST_Q_R, EST_R0, EST_RATE_KEEP, EST_RESISTANCE, EST_SF_SR, EST_SF_SS, EST_SIG, EST_SIGMA_K, EST_SIGMA_R,
                     EST_SLEW_K, EST_STARTED, EST_STEP, EST_STEP_AGE, EST_STEP_BAD, EST_STEP_BLEND, EST_STEP_N,
                     EST_STEP_ONSET, EST_STEP_SHARE, EST_STEP_TICKS, EST_STIFFNESS, EST_TRACK, EST_TRACK_K, EST_V0,
                     EST_V1, EST_V2, EST_V3, EST_V4, EST_VELOCITY, EST_VF, EST_V_OFFSET, EST_V_PREV, EST_W0, EST_W1,
                     EST_W2, EST_W3, EST_W4, EST_X, EST_XD, EST_XP, STEP_HISTORY, EST_STEP_R_OPEN, EST_STEP_RR,
                     EST_STEP_RS, R_FIT_SHARE, R_UNKNOWN_SHARE)
from .poly import model_scales

KIND_KALMAN = 0
KIND_BACKEMF = 1


@kernel
def nonlinear_at(ws, b, x):
    """alpha(x) and the spring force the linear model lacks, -k0 (k(x)/k0 - 1) x, at ``x``.

    The model's polynomials (axes.<name>.nonlinear) are read at the latest estimate: the force
    constant sets the force ``alpha(x) i`` and the back-EMF ``alpha(x) x'``, and the spring's
    part beyond ``k0 x`` enters the model step as a known force, held over the tick as ``f`` is.
    Without a polynomial this is ``alpha0, 0`` (and ``EST_ALPHA_X`` stays the alpha0 the
    estimator's constructor wrote)."""
    alpha = ws[b + EST_ALPHA]
    if ws[b + EST_NL_ON] == 0.0:
        return alpha, 0.0
    a_scale, k_scale = model_scales(ws, b, x)
    alpha *= a_scale
    ws[b + EST_ALPHA_X] = alpha
    return alpha, -ws[b + EST_STIFFNESS] * (k_scale - 1.0) * x


@kernel
def kalman_reset(ws, b, v, i, x0, has_x0):
    """Start from a sample taken at rest: x from the static deflection unless ``x0`` is given."""
    i -= ws[b + EST_I_OFFSET]
    v -= ws[b + EST_V_OFFSET]
    x = ws[b + EST_ALPHA] * i / ws[b + EST_STIFFNESS] if not has_x0 else x0
    ws[b + EST_X] = x                          # s = [x, 0, x, 0, 0]
    ws[b + EST_XD] = 0.0
    ws[b + EST_XP] = x
    ws[b + EST_E] = 0.0
    ws[b + EST_F] = 0.0
    for at in EST_FORCE_STEP_STATE:
        ws[b + at] = 0.0
    clear_motion_check(ws, b)
    for j in range(5):                         # V = W = 0
        ws[b + EST_V0 + j] = 0.0
        ws[b + EST_W0 + j] = 0.0
    ws[b + EST_DR] = 0.0
    ws[b + EST_P_DR] = ws[b + EST_P_DR0]
    # dR is presumed to be moving until its first blocks show whether it is (the rate decays below
    # the force-step detector's guard in three blocks if it does not move: DR_PRESUMED_S): an R
    # error present from the start leaves innovations of one sign before dR's first block has
    # moved it, and the detector took them for a 0.53 N step it kept (open loop, R 2 % off:
    # 83 um RMS; benchmarks/bench_accuracy.py (d))
    ws[b + EST_DR_RATE] = ws[b + EST_DR_RATE_RESET]
    for at in EST_STIFFNESS_STATE:
        ws[b + at] = 0.0
    ws[b + EST_P_DK] = ws[b + EST_P_DK0]
    ws[b + EST_DK_LEARNING] = 1.0 if ws[b + EST_DKE_LIMIT] == 0.0 else 0.0
    ws[b + EST_RESISTANCE] = ws[b + EST_R0]
    _clear_sums(ws, b)
    ws[b + EST_V_PREV] = v
    ws[b + EST_I_PREV] = i
    ws[b + EST_POSITION] = x
    ws[b + EST_VELOCITY] = 0.0
    ws[b + EST_STARTED] = 1.0
    amplifier_reset(ws, b, i)


@kernel
def amplifier_reset(ws, b, i):
    """The amplifier model at rest at the current ``i`` (offset removed)."""
    ws[b + EST_AMP_I] = i
    ws[b + EST_AMP_D] = 0.0
    ws[b + EST_AMP_CORR] = 0.0
    ws[b + EST_AMP_DI] = 0.0


@kernel
def amplifier_step(ws, b, u):
    """Run the amplifier model over the tick just ended, with ``u`` the command held over it.

    The sample at each end of a tick reads ``v = R i + L di/dt + alpha x'`` with ``di/dt`` of
    that instant; the measurement integrates ``v`` by the trapezoid and takes ``L di`` exactly,
    so it is off by ``L (dt/2 (di/dt(n) + di/dt(n-1)) - (i(n) - i(n-1)))``: large while the
    current slews inside a tick, at a bandwidth near the loop rate. The model is driven by the
    commands alone (no sensor noise): the second-order response ``vcmd identify electrical``
    fits (a PI loop behind a reconstruction filter), and its value of that difference is what
    the update takes out of ``z`` (``EST_AMP_CORR``). Without a model (``EST_AMP_ON`` = 0) it
    stays 0.
    """
    if ws[b + EST_AMP_ON] == 0.0:
        return
    c = b + EST_AMP_COEF
    i = ws[b + EST_AMP_I]
    d = ws[b + EST_AMP_D]
    ni = ws[c] * i + ws[c + 1] * d + ws[c + 4] * u          # exact over the held step (ZOH)
    nd = ws[c + 2] * i + ws[c + 3] * d + ws[c + 5] * u
    # (over the interval the estimator steps now: dt, or a late tick's, EST_STEP + 8)
    ws[b + EST_AMP_CORR] = ws[b + EST_L] * (0.5 * ws[b + EST_STEP + 8] * (nd + d) - (ni - i))
    ws[b + EST_AMP_DI] = ni - i
    ws[b + EST_AMP_I] = ni
    ws[b + EST_AMP_D] = nd


@kernel
def amplifier_run(ws, b, u_held, out):
    """:func:`amplifier_step` over a recording's commands (``u_held[n]`` held over the tick that
    ended at sample n): ``out[n]`` is sample n's correction."""
    for n in range(len(u_held)):
        amplifier_step(ws, b, u_held[n])
        out[n] = ws[b + EST_AMP_CORR]


@kernel
def _clear_sums(ws, b):
    ws[b + EST_ACC_N] = 0.0
    ws[b + EST_ACC_SS] = 0.0
    ws[b + EST_ACC_SR] = 0.0
    ws[b + EST_ACC_KK] = 0.0
    ws[b + EST_ACC_RK] = 0.0
    ws[b + EST_ACC_KR] = 0.0
    ws[b + EST_ACC_RKW] = 0.0


@kernel
def _track_rate(ws, b, at, change):
    """How fast a bias moves: the mean of |its change per block| per second, forgotten over
    0.1 s (``vcmd.estimators.kalman.RATE_FORGET_S``; the factor and the block's length are
    the constructor's, EST_RATE_KEEP and EST_BLOCK_S: a block is always ``EST_BLOCK`` ticks)."""
    keep = ws[b + EST_RATE_KEEP]
    ws[b + at] = keep * ws[b + at] + (1.0 - keep) * abs(change) / ws[b + EST_BLOCK_S]


@kernel
def kalman_update_resistance(ws, b):
    """Fold a block's innovations into the biases (information form):  P = (M^-1 + S'S/R)^-1.

    dR and dk (when tracked) have a scalar filter each, and each takes the innovations with
    the other's present effect removed. They are not filtered jointly on purpose: they average
    the innovations over very different times (dR over ``resistance_averaging_s``, since the
    electrical model's errors are correlated over many ticks and dR feeds them straight into
    x; dk over a few ticks, since a stiffness error shows within a scan period), and a joint
    filter would give both the shorter one. dk's variance never grows past its prior: with no
    excitation (the stage at rest) a block brings no information, and dk holds."""
    acc_n = ws[b + EST_ACC_N]
    dr = ws[b + EST_DR]
    dk = ws[b + EST_DK]
    acc_rk = ws[b + EST_ACC_RK]
    m = ws[b + EST_P_DR] + ws[b + EST_Q_R] * acc_n        # M = P + q n
    if m > 0.0:
        sigma_r = ws[b + EST_SIGMA_R]
        acc_ss = ws[b + EST_ACC_SS]
        p = 1.0 / (1.0 / m + acc_ss / sigma_r)
        new_dr = dr + p * (ws[b + EST_ACC_SR] - dr * acc_ss - dk * acc_rk) / sigma_r
        ws[b + EST_DR] = new_dr
        _track_rate(ws, b, EST_DR_RATE, new_dr - dr)    # (the force-step detector's guard, _force_step)
        ws[b + EST_P_DR] = p
        ws[b + EST_RESISTANCE] = ws[b + EST_R0] + ws[b + EST_DR]
    if ws[b + EST_TRACK_K] != 0.0 and ws[b + EST_DK_LEARNING] == 0.0:
        _start_stiffness(ws, b)
    if ws[b + EST_TRACK_K] != 0.0 and ws[b + EST_DK_LEARNING] != 0.0:
        sigma_k = ws[b + EST_SIGMA_K]
        acc_kk = ws[b + EST_ACC_KK]
        m = min(ws[b + EST_P_DK] + ws[b + EST_Q_K] * acc_n, ws[b + EST_P_DK0])
        p = 1.0 / (1.0 / m + acc_kk / sigma_k)
        new_dk = dk + p * (ws[b + EST_ACC_KR] - dk * acc_kk - dr * ws[b + EST_ACC_RKW]) / sigma_k
        dk_min, dk_max = _dk_bounds(ws, b)
        new_dk = dk_max if new_dk > dk_max else (dk_min if new_dk < dk_min else new_dk)
        _track_rate(ws, b, EST_DK_RATE, new_dk - dk)     # (the force-step detector's guard, _force_step)
        ws[b + EST_DK] = new_dk
        ws[b + EST_P_DK] = p
        if new_dk == dk_max or new_dk == dk_min:
            ws[b + EST_DK_PINNED] += ws[b + EST_BLOCK_S]
            if ws[b + EST_DK_PINNED] >= ws[b + EST_DK_PIN_S]:
                ws[b + EST_DK_BAD] = new_dk              # (the model check reports it: DK_PINNED_S)
        else:
            ws[b + EST_DK_PINNED] = 0.0
    _clear_sums(ws, b)


@kernel
def _dk_bounds(ws, b):
    """(least, most) dk may be: +-stiffness_bound k0, the least less the payload a brisk scan
    lets dk take up. A mass dm beyond the model reads at the scan's frequency w as a stiffness error of -w^2 dm
    (on the 5/4 Hz Lissajous, 10 % of sim-xy's 6.3 kg is 400-625 N/m, past the 369 N/m bound, and
    dk on its bound tripped a stage the filter could follow: benchmarks/README.md, stop 30). w^2
    is the excitation gate's sqrt(mean x'^2 / x^2) squared, x^2 floored as there. A payload
    added is the change a bench sees; mass taken off below the commissioned stage is not, and a
    stiffer-looking stage (stuck, or dk chasing a warm coil's dR) keeps the plain bound above."""
    x2 = max(ws[b + EST_EXC_X2], ws[b + EST_EXC_W] * ws[b + EST_EXC_X2_MIN])
    w2 = ws[b + EST_EXC_V2] / x2 if x2 > 0.0 else 0.0
    return -ws[b + EST_DK_MAX] - ws[b + EST_DK_MASS] * w2, ws[b + EST_DK_MAX]


@kernel
def _start_stiffness(ws, b):
    """At a block's end, before dk learns: start it once a stiffness error fits the innovations
    of the last STIFFNESS_EVIDENCE_S by EST_DKE_LIMIT sigma^2, from that fit (the evidence is dk's
    information so far:  P = (P0^-1 + K'K / s)^-1,  dk = P K'r / s). A step being measured when dk
    starts, found while the evidence was already warm, was the stiffness error's first
    innovations: it is dropped (_force_step). On a stage that is its model dk never starts, so a
    cable pull never meets dk's first learning (benchmarks/README.md, stop 29)."""
    kk = ws[b + EST_DKE_KK]
    if kk <= 0.0:
        return
    sigma_k = ws[b + EST_SIGMA_K]
    kr = ws[b + EST_DKE_KR]
    stat = kr * kr / (kk * sigma_k)
    ws[b + EST_DKE_STAT] = stat
    if stat <= ws[b + EST_DKE_LIMIT]:
        return
    ws[b + EST_DK_LEARNING] = 1.0
    p = 1.0 / (1.0 / ws[b + EST_P_DK0] + kk / sigma_k)
    dk = p * kr / sigma_k
    dk_min, dk_max = _dk_bounds(ws, b)
    ws[b + EST_DK] = dk_max if dk > dk_max else (dk_min if dk < dk_min else dk)
    ws[b + EST_P_DK] = p
    if ws[b + EST_STEP_N] > 0.0 and ws[b + EST_STEP_WARM] != 0.0:
        ws[b + EST_STEP_DROP] = 1.0
        ws[b + EST_STEP_N] = max(ws[b + EST_STEP_N], ws[b + EST_STEP_LET_GO])


@kernel
def _stiffness_excited(ws, b):
    """Whether this tick may teach dk: only while the scan moves fast enough next to the
    resonance. Below it the stiffness's signature in the back-EMF (in quadrature with i) is
    that of R rippling at twice the scan's frequency as the coil heats and cools with i^2: on
    the 0.15 Hz circle a 20 K/W coil's ripple reads as a 25 % stiffness error (the estimate
    25-45 um off, "stage not moving"), and a coil 3 % warm, while dR converges, pushed dk to its
    bound (30 um). Near the resonance the stiffness's signature is some 100 times larger and the
    ripple 30 times smaller. The scan's frequency is the estimate's own, sqrt(mean x'^2 / mean
    x^2) over the last second; dk holds while the gate is shut (docs/estimator.md)."""
    lam = ws[b + EST_EXC_LAMBDA]
    x = ws[b + EST_POSITION]
    xd = ws[b + EST_VELOCITY]
    x2 = lam * ws[b + EST_EXC_X2] + (1.0 - lam) * x * x
    v2 = lam * ws[b + EST_EXC_V2] + (1.0 - lam) * xd * xd
    w = lam * ws[b + EST_EXC_W] + (1.0 - lam)
    ws[b + EST_EXC_X2] = x2
    ws[b + EST_EXC_V2] = v2
    ws[b + EST_EXC_W] = w
    # (x^2 has a floor: from rest, the first ms of a blend-in would otherwise read as a fast
    # scan, dk learn there and hold what it learned once the gate shut: 70 um on the circle)
    return v2 >= ws[b + EST_EXC_W2_MIN] * max(x2, w * ws[b + EST_EXC_X2_MIN])


@kernel
def kalman_update(ws, b, v, i):
    """Fold in one sample; return the position estimate [m]."""
    if ws[b + EST_STARTED] == 0.0:
        kalman_reset(ws, b, v, i, 0.0, False)
        return ws[b + EST_POSITION]
    v -= ws[b + EST_V_OFFSET]
    i -= ws[b + EST_I_OFFSET]
    v_prev = ws[b + EST_V_PREV]
    i_prev = ws[b + EST_I_PREV]
    alpha, f_spring = nonlinear_at(ws, b, ws[b + EST_POSITION])
    st = b + EST_STEP
    p00 = ws[st]
    p01 = ws[st + 1]
    p10 = ws[st + 2]
    p11 = ws[st + 3]
    b00 = ws[st + 4]
    b01 = ws[st + 5]
    b10 = ws[st + 6]
    b11 = ws[st + 7]
    dt = ws[st + 8]
    half_dt = ws[st + 9]
    gf0 = ws[st + 10]
    gf1 = ws[st + 11]
    lam = ws[st + 12]
    x = ws[b + EST_X]
    xd = ws[b + EST_XD]
    e = ws[b + EST_E]
    f = ws[b + EST_F]
    u_prev = alpha * i_prev
    u = alpha * i
    # predict: s- = F s + B [u(n-1), u(n)]; the force f acts as u does, held over the step, and
    # beside it the spring's force beyond k0 x (0 on a linear model)
    xm = p00 * x + p01 * xd + b00 * u_prev + b01 * u + gf0 * (f + f_spring)
    xdm = p10 * x + p11 * xd + b10 * u_prev + b11 * u + gf1 * (f + f_spring)
    xpm = x
    fm = lam * f
    # measure: eq. 3 over one sample with the configured R, trapezoid rule, L term exact, less
    # what the trapezoid makes of the amplifier's slew inside the tick (amplifier_step; else 0)
    c = half_dt * (i + i_prev) / alpha
    z = (half_dt * (v + v_prev) - ws[b + EST_L] * (i - i_prev) - ws[b + EST_AMP_CORR]) / alpha \
        - ws[b + EST_R0] * c
    r = z - (xm - xpm + e * dt)                        # innovation  y = z - H s-
    y_motion = z - ws[b + EST_DR] * c - e * dt         # the motion the back-EMF shows, R as tracked
    # update: s = s- + K y
    k0 = ws[b + EST_K0]
    k1 = ws[b + EST_K1]
    k2 = ws[b + EST_K2]
    k3 = ws[b + EST_K3]
    k4 = ws[b + EST_K4]
    s0 = xm + k0 * r
    s1 = xdm + k1 * r
    ws[b + EST_X] = s0
    ws[b + EST_XD] = s1
    ws[b + EST_XP] = xpm + k2 * r
    ws[b + EST_E] = e + k3 * r
    ws[b + EST_F] = fm + k4 * r
    s_r = 0.0                                          # S, for the force-step detector
    wk = 1.0                                           # the tick's weight in the biases' filter
    # a tick whose current steps hard carries what the sampled model misses of L di (less with
    # the amplifier modelled, docs/estimator.md): the dk filter and the force-step detector
    # weigh it down. The step is the amplifier model's when there is one: the measured one holds
    # the sensor's noise, and a weight that depends on the noise in the innovation biases what
    # it weighs (dk on the biflex stage by -25 N/m from 76 uA)
    slew_w = 1.0
    gate = 0.0                                         # 1 while the excitation gate lets dk learn
    if ws[b + EST_TRACK_K] != 0.0 or ws[b + EST_CUSUM_LIMIT] != 0.0:
        di = ws[b + EST_AMP_DI] if ws[b + EST_AMP_ON] != 0.0 else i - i_prev
        slew_w = 1.0 / (1.0 + ws[b + EST_SLEW_K] * di * di)
        wk = slew_w if ws[b + EST_STEP_N] <= 0.0 else 0.0     # (none while a force step is measured)
        if ws[b + EST_TRACK_K] != 0.0:
            gate = 1.0 if _stiffness_excited(ws, b) else 0.0
            if gate == 0.0 or ws[b + EST_DK_LEARNING] == 0.0:
                wk = 0.0
    if ws[b + EST_TRACK] != 0.0 or ws[b + EST_TRACK_K] != 0.0:
        V0 = ws[b + EST_V0]
        V1 = ws[b + EST_V1]
        V3 = ws[b + EST_V3]
        V4 = ws[b + EST_V4]
        # sensitivity to dR: U = F V;  S = H U + c;  V = U - K S
        U0 = p00 * V0 + p01 * V1 + gf0 * V4
        U1 = p10 * V0 + p11 * V1 + gf1 * V4
        U2 = V0
        U4 = lam * V4
        S = U0 - U2 + V3 * dt + c
        s_r = S
        nV0 = U0 - k0 * S
        nV1 = U1 - k1 * S
        ws[b + EST_V0] = nV0
        ws[b + EST_V1] = nV1
        ws[b + EST_V2] = U2 - k2 * S
        ws[b + EST_V3] = V3 - k3 * S
        ws[b + EST_V4] = U4 - k4 * S
        dr = ws[b + EST_DR]
        nW0 = 0.0
        nW1 = 0.0
        if ws[b + EST_TRACK_K] != 0.0:
            # sensitivity to dk, which acts as a force -dk x(n-1):  U = F W - G x;  S = H U;
            # W = U - K S
            W0 = ws[b + EST_W0]
            W1 = ws[b + EST_W1]
            W3 = ws[b + EST_W3]
            W4 = ws[b + EST_W4]
            x_last = ws[b + EST_POSITION]
            T0 = p00 * W0 + p01 * W1 + gf0 * W4 - gf0 * x_last
            T1 = p10 * W0 + p11 * W1 + gf1 * W4 - gf1 * x_last
            T2 = W0
            T4 = lam * W4
            Sk = T0 - T2 + W3 * dt
            nW0 = T0 - k0 * Sk
            nW1 = T1 - k1 * Sk
            ws[b + EST_W0] = nW0
            ws[b + EST_W1] = nW1
            ws[b + EST_W2] = T2 - k2 * Sk
            ws[b + EST_W3] = W3 - k3 * Sk
            ws[b + EST_W4] = T4 - k4 * Sk
            ws[b + EST_ACC_KK] += wk * Sk * Sk
            ws[b + EST_ACC_RKW] += wk * S * Sk
            ws[b + EST_ACC_KR] += wk * Sk * r
            ws[b + EST_ACC_RK] += S * Sk
            ws[b + EST_INNOVATION] = r - S * dr - Sk * ws[b + EST_DK]
            if ws[b + EST_DK_LEARNING] == 0.0:
                # the evidence for a stiffness error, while dk does not learn yet: the innovations
                # net of dR and of a step as measured, where the gate is open (_start_stiffness)
                we = slew_w * gate
                keep = ws[b + EST_DKE_KEEP]
                net = ws[b + EST_INNOVATION] - ws[b + EST_STEP_SHARE]
                ws[b + EST_DKE_KR] = keep * ws[b + EST_DKE_KR] + we * Sk * net
                ws[b + EST_DKE_KK] = keep * ws[b + EST_DKE_KK] + we * Sk * Sk
        else:
            ws[b + EST_INNOVATION] = r - S * dr
        # the biases' filter, in information form over a block of ticks (while a force step is
        # measured, with the step's share as measured so far taken out)
        if ws[b + EST_TRACK] != 0.0:
            ws[b + EST_ACC_SS] += S * S
            ws[b + EST_ACC_SR] += S * (r - ws[b + EST_STEP_SHARE])
        ws[b + EST_ACC_N] += 1.0
        if ws[b + EST_ACC_N] >= ws[b + EST_BLOCK]:
            kalman_update_resistance(ws, b)
        dr = ws[b + EST_DR]
        # x takes dk through a lag of tens of ms: a block's update moves dk by up to tens of N/m
        # while it converges, W dk by some 20 um in one tick, and that jump, through the PID's
        # derivative, rang sim-bench's 380 Hz coil mode until the force-step detector took the
        # ringing for a 2.4 N step (the Lissajous tripped at 0.73 s). dR needs none: V dR moves
        # by nanometres a block
        dk = 0.0
        if ws[b + EST_TRACK_K] != 0.0:
            dk = ws[b + EST_DK_APPLIED]
            dk += (ws[b + EST_DK] - dk) * ws[b + EST_DK_BLEND]
            ws[b + EST_DK_APPLIED] = dk
        position = s0 + nV0 * dr + nW0 * dk               # x = s + V dR + W dk
        ws[b + EST_VELOCITY] = s1 + nV1 * dr + nW1 * dk
    else:
        position = s0
        ws[b + EST_VELOCITY] = s1
        ws[b + EST_INNOVATION] = r
    if ws[b + EST_CUSUM_LIMIT] != 0.0:
        dx, dv = _force_step(ws, b, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3, slew_w, s_r)
        position += dx
        ws[b + EST_VELOCITY] += dv
    if ws[b + EST_MV_LAMBDA] != 0.0 and dt == ws[b + EST_DT]:
        # the motion check, against the estimate's own motion over the tick: the model's, the
        # filter's correction and a force step as measured so far (which the model alone lacks
        # until it is folded in: a cable pull's transient would pass for a motion not seen). A
        # late tick of a host-sampled driver (set_interval) is left out: one long interval, its
        # motion many periods', would weigh in the fit as that many ticks at once
        _motion_check(ws, b, y_motion, position - ws[b + EST_POSITION], c)
    ws[b + EST_POSITION] = position
    ws[b + EST_V_PREV] = v
    ws[b + EST_I_PREV] = i
    return position


@kernel
def clear_motion_check(ws, b):
    """Forget what the motion check has summed (a reset, an excitation's end, a hold)."""
    for at in EST_MOTION_STATE:
        ws[b + at] = 0.0


@kernel
def _motion_check(ws, b, y, m, c):
    """Fold one tick into the motion check; every ``EST_MV_EVERY`` ticks, take its verdict.

    y = a m + rho c + noise, by least squares with exponential forgetting: y is the motion the
    back-EMF shows over the tick (eq. 3, with the R tracked so far), m the estimate's motion
    over it, c the regressor of a change of R (what is left of one the tracking has not taken
    up yet). A healthy stage shows a = 1 (0.98 with a stiffness 2 % off); a stuck one a = 0,
    while the estimate, which trusts its model below resonance, follows the reference. Fitting
    rho beside a is what keeps a change of R from passing for a stage that stopped: on a slow
    scan the two are nearly alike over tens of ms (the force-step detector cannot tell them
    apart), not over the forgetting time, where the current changes sign and the velocity
    does not. EST_MV_Z = (fraction - a) / the standard error of a, from the residual: large
    only when a is far below the fraction and well measured (the stage moving, the fit well
    conditioned); while the estimate moves slower than ``protection.motion_check_velocity_m_per_s``
    (RMS over the window) there is no motion to miss, and no verdict."""
    lam = ws[b + EST_MV_LAMBDA]
    ws[b + EST_MV_MM] = lam * ws[b + EST_MV_MM] + m * m
    ws[b + EST_MV_MC] = lam * ws[b + EST_MV_MC] + m * c
    ws[b + EST_MV_CC] = lam * ws[b + EST_MV_CC] + c * c
    ws[b + EST_MV_YM] = lam * ws[b + EST_MV_YM] + y * m
    ws[b + EST_MV_YC] = lam * ws[b + EST_MV_YC] + y * c
    ws[b + EST_MV_YY] = lam * ws[b + EST_MV_YY] + y * y
    n = lam * ws[b + EST_MV_N] + 1.0
    ws[b + EST_MV_N] = n
    count = ws[b + EST_MV_COUNT] + 1.0
    if count < ws[b + EST_MV_EVERY]:
        ws[b + EST_MV_COUNT] = count
        return
    ws[b + EST_MV_COUNT] = 0.0
    smm = ws[b + EST_MV_MM]
    if smm < n * ws[b + EST_MV_M2_MIN]:
        # the estimate hardly moves: what motion it has is the model's answer to the current
        # sensor's noise (0.13 um/s RMS on a hold, against 0.8 mm/s on the slow circle), which
        # the stage does not make either, so a is well measured and near 0 on a healthy hold.
        # No verdict, and the window starts again: the fit of a motion that begins must not
        # carry the hold's (a daemon's scan after a hold tripped 0.2 s into its blend-in)
        clear_motion_check(ws, b)
        return
    if n * (1.0 - lam) < 0.5:                      # under half a forgetting time of ticks yet
        ws[b + EST_MV_Z] = 0.0
        return
    smc = ws[b + EST_MV_MC]
    scc = ws[b + EST_MV_CC]
    sym = ws[b + EST_MV_YM]
    syc = ws[b + EST_MV_YC]
    det = smm * scc - smc * smc                    # (S'S) of the regressors [m, c]
    if not det > 1e-12 * smm * scc:                # (collinear, or nothing moved: no verdict)
        ws[b + EST_MV_Z] = 0.0
        return
    a = (sym * scc - syc * smc) / det              # theta = (S'S)^-1 S'y
    rho = (syc * smm - sym * smc) / det
    res = ws[b + EST_MV_YY] - a * sym - rho * syc  # y'y - theta' S'y
    var_a = max(res, 0.0) / max(n - 2.0, 1.0) * scc / det
    ws[b + EST_MV_A] = a
    z = (ws[b + EST_MV_FRACTION] - a) / var_a ** 0.5 if var_a > 0.0 else 0.0
    # the verdict the model check reads is the least of the last three (30 ms): a motion that
    # has just begun, or one tick's odd sample, does not trip on one verdict
    ws[b + EST_MV_Z] = min(z, ws[b + EST_MV_Z1], ws[b + EST_MV_Z2])
    ws[b + EST_MV_Z2] = ws[b + EST_MV_Z1]
    ws[b + EST_MV_Z1] = z


@kernel
def _step_sensitivity(ws, v, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3):
    """V = (I - K H)(F V + G): the filter's sensitivity to a unit force step, one tick on; S_f."""
    V0 = ws[v]
    V1 = ws[v + 1]
    U0 = p00 * V0 + p01 * V1 + gf0
    U1 = p10 * V0 + p11 * V1 + gf1
    U3 = ws[v + 3]
    Sf = U0 - V0 + U3 * dt
    ws[v] = U0 - k0 * Sf
    ws[v + 1] = U1 - k1 * Sf
    ws[v + 2] = V0 - k2 * Sf
    ws[v + 3] = U3 - k3 * Sf
    return Sf


@kernel
def _onset_fit(ws, b, n, d):
    """The sums of the GLR for a step that began ``d`` ticks ago (``d + 1`` kept innovations):
    ``sum w S_f^2`` and ``sum w S_f r``, ``S_f(j)`` against ``r(now - d + j)``."""
    ss = 0.0
    sr = 0.0
    for j in range(d + 1):
        at = (n - 1 - d + j) % STEP_HISTORY
        sj = ws[b + EST_SIG + j]
        w = ws[b + EST_HIST_W + at]
        ss += w * sj * sj
        sr += w * sj * ws[b + EST_HIST + at]
    return ss, sr


@kernel
def _best_onset(ws, b, n, first, stop, stride, best, best_d, best_ss, best_sr):
    """The onsets ``first, first + stride, ... < stop`` tried against the best so far: the best
    ``(stat, d, ss, sr)`` after them."""
    for d in range(first, stop, stride):
        ss, sr = _onset_fit(ws, b, n, d)
        stat = sr * sr / ss
        if stat > best:
            best = stat
            best_d = d
            best_ss = ss
            best_sr = sr
    return best, best_d, best_ss, best_sr


@kernel
def _date_step(ws, b, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3):
    """Where a just-detected step began: of the onsets over the kept innovations (every fourth
    tick, searched coarse to fine), the one whose signature fits them best (the generalised
    likelihood ratio, (sum S r)^2 / sum S^2); its sums start the measurement, and V_f is run up
    to now.

    Coarse to fine: every sixteenth onset first, then every fourth within 12 ticks of the best of
    those. The ratio changes slowly with the onset (the signature's own time scale is ms), and
    each onset costs as many terms as it is old: all 128 cost 33 000 terms, 72 us in one tick
    here, and a coil still warming (R converging) raises an alarm every few ms for a second. The
    two passes cost a third of that (benchmarks/README.md, "The force-step detector's cost").
    """
    n = int(ws[b + EST_HIST_N])
    depth = min(n, STEP_HISTORY)
    best, best_d, best_ss, best_sr = _best_onset(ws, b, n, 15, depth, 16, -1.0, 0, 0.0, 0.0)
    coarse = best_d if best >= 0.0 else 15      # (none under 16 innovations: the fine pass is all)
    best, best_d, best_ss, best_sr = _best_onset(ws, b, n, max(3, coarse - 12), min(depth, coarse + 13), 4,
                                                 best, best_d, best_ss, best_sr)
    # a coil warmer than R0 (dR still catching up) leaves innovations of one sign too, in
    # phase with the current: the step is taken only if it fits them better than a change of R
    # over the same ticks, adds to what R explains, and stands out of the noise by the CUSUM's
    # limit (in sigma^2)
    rr = 0.0
    rs = 0.0
    fr = 0.0
    for j in range(best_d + 1):
        at = (n - 1 - best_d + j) % STEP_HISTORY
        sj = ws[b + EST_HIST_R + at]
        w = ws[b + EST_HIST_W + at]
        rr += w * sj * sj
        rs += w * sj * ws[b + EST_HIST + at]
        fr += w * sj * ws[b + EST_SIG + j]
    extra = best
    if rr > 0.0:
        det = best_ss * rr - fr * fr
        if det <= 0.0:
            return False
        joint = (rr * best_sr * best_sr - 2.0 * fr * best_sr * rs + best_ss * rs * rs) / det
        if rs * rs / rr >= best:
            return False                       # a change of R fits them better than a step
        extra = joint - rs * rs / rr
    if extra < 0.0 or best * ws[b + EST_INV_SIGMA] * ws[b + EST_INV_SIGMA] < ws[b + EST_CUSUM_LIMIT]:
        return False                           # (a step too small to be told from the noise)
    if best_d + 4 >= depth and depth == STEP_HISTORY:
        # no onset inside the kept innovations: a bias older than they are is no step (an R
        # still converging from its commissioning tolerance leaves one; tests/test_estimators.py)
        return False
    ws[b + EST_STEP_WARM] = 1.0 if (ws[b + EST_DK_LEARNING] == 0.0 and ws[b + EST_TRACK_K] != 0.0
                                    and ws[b + EST_DKE_STAT] > ws[b + EST_DKE_WARM]) else 0.0
    ws[b + EST_STEP_DROP] = 0.0
    ws[b + EST_STEP_WAITED] = 0.0
    # while dR knows nothing (a start, before the current has flowed long), a step and an R off
    # its commissioning value fit the first innovations alike: a coil 3 % warm on the 5/4 Hz
    # Lissajous was taken for 116 and 169 mN steps at 44.4 and 39.6 sigma^2, R fitting 44.3 and
    # 39.5, and dk then chased what they left (34 um RMS). Refusing here also refused a real pull
    # at the scan's first tick; over the whole measurement the two part (_force_step's fold)
    ws[b + EST_STEP_R_OPEN] = 1.0 if ws[b + EST_P_DR] > R_UNKNOWN_SHARE * ws[b + EST_P_DR0] else 0.0
    ws[b + EST_STEP_RR] = rr
    ws[b + EST_STEP_RS] = rs
    ws[b + EST_SF_SS] = best_ss
    ws[b + EST_SF_SR] = best_sr
    ws[b + EST_STEP_AGE] = best_d
    for j in range(5):
        ws[b + EST_VF + j] = 0.0
    for j in range(best_d + 1):
        _step_sensitivity(ws, b + EST_VF, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3)
    return True


@kernel
def _judge_step(ws, b, df):
    """A step beyond EST_DF_MAX, or one that brings the external force found so far beyond it,
    is no bench's force but a fault (the model check reports it): a stuck stage looks like a
    force that grows as the loop pushes, and on a slow scan it can be found as a series of
    steps each under the limit."""
    worst = max(abs(df), abs(ws[b + EST_F] + df))
    if worst > ws[b + EST_DF_MAX]:
        ws[b + EST_STEP_BAD] = worst


@kernel
def _force_step(ws, b, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3, wk, s_r):
    """A force step, found and measured from the innovations; returns (dx, dv) for this tick.

    A step shows in the back-EMF only while the stage moves to its new rest (tens of ms to a
    few s here), as innovations of one sign. A two-sided CUSUM finds it; the kept innovations
    date it (:func:`_date_step`); the filter's sensitivity to a unit step (which depends on
    the design only) gives its signature, and its size is the least-squares fit of that
    signature to the innovations since the onset, with a prior on its size. x = s + V_f dF
    (Friedland's split, as for dR). After ``EST_STEP_TICKS`` the step is folded into the state
    and into f, which holds it from then on: s += V_f dF, f += dF, exactly."""
    r = ws[b + EST_INNOVATION]
    n = int(ws[b + EST_HIST_N])
    ws[b + EST_HIST + n % STEP_HISTORY] = r
    ws[b + EST_HIST_R + n % STEP_HISTORY] = s_r
    # (wk: the tick's slew weight, kalman_update)
    ws[b + EST_HIST_W + n % STEP_HISTORY] = wk
    ws[b + EST_HIST_N] = n + 1
    if ws[b + EST_STEP_N] > 0.0:
        sf = _step_sensitivity(ws, b + EST_VF, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3)
        prior = ws[b + EST_DF_PRIOR]
        ws[b + EST_SF_SS] += wk * sf * sf
        ws[b + EST_SF_SR] += wk * sf * r
        if ws[b + EST_STEP_R_OPEN] != 0.0:
            ws[b + EST_STEP_RR] += wk * s_r * s_r
            ws[b + EST_STEP_RS] += wk * s_r * r
        df = ws[b + EST_SF_SR] / (ws[b + EST_SF_SS] + prior)
        _judge_step(ws, b, df)
        if ws[b + EST_STEP_DROP] != 0.0:
            df = 0.0                                     # (dropped: x lets go of it, _start_stiffness)
        # (the model check still judges the innovation with the step's share in it: a stuck
        # stage or a shorted coil leaves innovations a step could partly explain, and must not
        # hide)
        ws[b + EST_STEP_SHARE] = sf * df
        # x takes the step as measured through a first-order lag of a few ms, not tick by tick:
        # the step began ms before it was found, a jump of x would kick the PID's derivative,
        # and dF answering each innovation at once would be a gain far above the filter's own
        # that the loop and the sampled model's L-di error turn into an oscillation
        applied = ws[b + EST_DF_APPLIED]
        applied += (df - applied) * ws[b + EST_STEP_BLEND]
        ws[b + EST_DF_APPLIED] = applied
        dx = ws[b + EST_VF] * applied
        dv = ws[b + EST_VF + 1] * applied
        ws[b + EST_STEP_N] -= 1.0
        if (ws[b + EST_STEP_N] <= 0.0 and ws[b + EST_STEP_WARM] != 0.0 and ws[b + EST_DK_LEARNING] == 0.0
                and ws[b + EST_DKE_STAT] > ws[b + EST_DKE_WARM]
                and ws[b + EST_STEP_WAITED] < ws[b + EST_STEP_WAIT_MAX]):
            ws[b + EST_STEP_N] = 1.0                     # a warm step's fold waits for dk's verdict
            ws[b + EST_STEP_WAITED] += 1.0
        if ws[b + EST_STEP_N] <= 0.0 and ws[b + EST_STEP_R_OPEN] != 0.0 and ws[b + EST_STEP_DROP] == 0.0:
            # a step dated while dR knew nothing, at its fold: dropped (x lets go of it, dR
            # learns) if a change of R fits its innovations about as well
            ws[b + EST_STEP_R_OPEN] = 0.0
            rr = ws[b + EST_STEP_RR]
            ss = ws[b + EST_SF_SS]
            if rr > 0.0 and ss > 0.0 and ws[b + EST_STEP_RS] ** 2 / rr >= R_FIT_SHARE * ws[b + EST_SF_SR] ** 2 / ss:
                ws[b + EST_STEP_DROP] = 1.0
                ws[b + EST_STEP_N] = ws[b + EST_STEP_LET_GO]
        if ws[b + EST_STEP_N] <= 0.0:
            ws[b + EST_CUSUM_HI] = 0.0
            ws[b + EST_CUSUM_LO] = 0.0
            if ws[b + EST_STEP_DROP] == 0.0:
                for j in range(4):                       # fold: s += V_f dF, f += dF
                    ws[b + EST_X + j] += ws[b + EST_VF + j] * applied
                ws[b + EST_F] += applied
            ws[b + EST_STEP_DROP] = 0.0
            ws[b + EST_STEP_WAITED] = 0.0
            ws[b + EST_DF_APPLIED] = 0.0
            ws[b + EST_STEP_SHARE] = 0.0
            ws[b + EST_HIST_N] = 0.0                     # the folded step's innovations date no other
        return dx, dv
    y = wk * r * ws[b + EST_INV_SIGMA]
    drift = ws[b + EST_CUSUM_DRIFT]
    hi = max(0.0, ws[b + EST_CUSUM_HI] + y - drift)
    lo = max(0.0, ws[b + EST_CUSUM_LO] - y - drift)
    if ws[b + EST_DR_RATE] > ws[b + EST_DR_RATE_MAX] or (ws[b + EST_TRACK_K] != 0.0 and ws[b + EST_DKE_LIMIT] > 0.0
                                                       and ws[b + EST_DK_RATE] > ws[b + EST_DK_RATE_MAX]):
        # dR is still catching up (a coil warmer than R0 at a start): its error leaves
        # innovations of one sign that the CUSUM takes for steps, and each folded in stays in f
        # for good. On a 5/4 Hz Lissajous a coil 3 % warm passed as six steps adding to 1.26 N,
        # the estimate 340 um off and no fault. No alarm while dR moves this fast, nor while dk
        # does after it started on evidence (settling: DK_RATE_MAX_PER_S; dk learning from the
        # start, stiffness_evidence_sigma2 0, is as before stop 29, without this guard)
        hi = 0.0
        lo = 0.0
    limit = ws[b + EST_CUSUM_LIMIT]
    dx = 0.0
    dv = 0.0
    if (hi > limit or lo > limit) and n >= 8:
        hi = 0.0
        lo = 0.0
        if _date_step(ws, b, p00, p01, p10, p11, gf0, gf1, dt, k0, k1, k2, k3):
            ws[b + EST_STEP_N] = ws[b + EST_STEP_TICKS]
            df = ws[b + EST_SF_SR] / (ws[b + EST_SF_SS] + ws[b + EST_DF_PRIOR])
            _judge_step(ws, b, df)
            applied = df * ws[b + EST_STEP_BLEND]
            ws[b + EST_DF_APPLIED] = applied
            dx = ws[b + EST_VF] * applied
            dv = ws[b + EST_VF + 1] * applied
    ws[b + EST_CUSUM_HI] = hi
    ws[b + EST_CUSUM_LO] = lo
    return dx, dv


@kernel
def kalman_run(ws, b, v, i, u_held, out, first, steps):
    """:func:`kalman_update` over arrays of samples (offsets not yet removed): a recording;
    ``u_held[n]`` is the command held over the tick that ended at sample n (for the amplifier
    model; unused without one).

    Each force step folded in is logged as a row ``[onset, dF]`` of ``steps`` (while rows are
    left), the onset counted in samples from ``first`` (the sample ``v[0]`` is): the offline
    smoother takes them as known inputs (vcmd.estimators.smoother). Returns how many were
    folded. A step still being measured at the end is not logged (its size is not settled)."""
    folded = 0
    for n in range(len(v)):
        measuring = ws[b + EST_STEP_N] > 0.0
        f = ws[b + EST_F]
        amplifier_step(ws, b, u_held[n])
        out[n] = kalman_update(ws, b, v[n], i[n])
        if ws[b + EST_STEP_N] > 0.0:
            if not measuring:                  # found at this sample, dated EST_STEP_AGE back
                ws[b + EST_STEP_ONSET] = first + n - ws[b + EST_STEP_AGE]
        elif measuring:                        # folded in at this sample
            if folded < steps.shape[0]:
                steps[folded, 0] = ws[b + EST_STEP_ONSET]
                steps[folded, 1] = ws[b + EST_F] - f
            folded += 1
    return folded


@kernel
def backemf_reset(ws, b, v, i, x0, has_x0):
    ws[b + EST_POSITION] = x0 if has_x0 else 0.0
    ws[b + EST_V_PREV] = v - ws[b + EST_V_OFFSET]
    ws[b + EST_I_PREV] = i - ws[b + EST_I_OFFSET]
    ws[b + EST_STARTED] = 1.0
    amplifier_reset(ws, b, i - ws[b + EST_I_OFFSET])


@kernel
def backemf_update(ws, b, v, i):
    """d(alpha x) = dt/2 [(v - R i)(n) + (v - R i)(n-1)] - L (i(n) - i(n-1))"""
    if ws[b + EST_STARTED] == 0.0:
        backemf_reset(ws, b, v, i, 0.0, False)
        return ws[b + EST_POSITION]
    v -= ws[b + EST_V_OFFSET]
    i -= ws[b + EST_I_OFFSET]
    dt = ws[b + EST_STEP + 8]
    v_prev = ws[b + EST_V_PREV]
    i_prev = ws[b + EST_I_PREV]
    dpsi = 0.5 * dt * (v + v_prev - ws[b + EST_RESISTANCE] * (i + i_prev)) - ws[b + EST_L] * (i - i_prev) \
        - ws[b + EST_AMP_CORR]
    alpha, _ = nonlinear_at(ws, b, ws[b + EST_POSITION])
    step = dpsi / alpha
    ws[b + EST_VELOCITY] = step / dt
    position = ws[b + EST_POSITION] + step
    ws[b + EST_POSITION] = position
    ws[b + EST_V_PREV] = v
    ws[b + EST_I_PREV] = i
    return position


@kernel
def estimator_update(ws, b, v, i, u_prev):
    """Fold in the sample ``v, i``, taken after ``u_prev`` was held over the tick."""
    amplifier_step(ws, b, u_prev)
    if ws[b + EST_KIND] == KIND_BACKEMF:
        return backemf_update(ws, b, v, i)
    return kalman_update(ws, b, v, i)

