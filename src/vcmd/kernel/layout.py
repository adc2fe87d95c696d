"""Where every number of the kernel lives: named offsets into flat float64 arrays.

The kernel (:mod:`vcmd.kernel`) runs over explicit state, not objects, so that one compiled
call can do a whole tick of every axis with no allocation. Each axis owns a block of
``AXIS_BLOCK`` floats in the controller's workspace ``ws``, at ``axis_base(k)``; inside it
the offsets below name each value. Flags and counters are floats too (exact to 2**53).
The Python classes (:class:`~vcmd.estimators.kalman.KalmanEstimator`,
:class:`~vcmd.pid.PID`, :class:`~vcmd.controller.Axis`) are views onto these blocks, so the
tick and the code that commands it read and write the same numbers.

The simulator has a workspace of its own (``SIM_*`` and, per channel, ``PL_*``), because a
real bench's plant is not in the controller's memory.
"""

from __future__ import annotations


class _Counter:
    def __init__(self) -> None:
        self.n = 0

    def __call__(self, size: int = 1) -> int:
        at, self.n = self.n, self.n + size
        return at


_a = _Counter()
# -- the estimator (kalman: the bias-free state s, its dR sensitivity V, the dR filter) ------
EST_KIND = _a()           # 0 kalman, 1 backemf
EST_STARTED = _a()
EST_X = _a()              # s = [x, x', x_prev, e, f]
EST_XD = _a()
EST_XP = _a()
EST_E = _a()
EST_F = _a()              # the external force [N] (0 unless estimator.track_force)
EST_V0 = _a()             # V = d s / d dR
EST_V1 = _a()
EST_V2 = _a()
EST_V3 = _a()
EST_V4 = _a()
EST_W0 = _a()             # W = d s / d dk (the stiffness error)
EST_W1 = _a()
EST_W2 = _a()
EST_W3 = _a()
EST_W4 = _a()
EST_DR = _a()
EST_P_DR = _a()
EST_P_DR0 = _a()          # dR's variance at a reset
EST_DK = _a()             # the stiffness error [N/m] (estimator.track_stiffness)
EST_P_DK = _a()
EST_P_DK0 = _a()          # dk's variance at a reset, and the most it grows to (no excitation)
EST_DK_MAX = _a()         # dk is at most this, and at least its negative less EST_DK_MASS w^2 [N/m]
EST_DK_MASS = _a()        # the payload dk may take up on a brisk scan [kg] (estimator.payload_bound)
EST_DK_APPLIED = _a()     # dk as x takes it: through a first-order lag (kalman_update)
EST_DK_BLEND = _a()       # that lag's share per tick, 1 - exp(-dt / STIFFNESS_BLEND_S)
EST_Q_K = _a()            # dk's random walk per tick [(N/m)^2]
EST_DK_LEARNING = _a()    # 1 once dk learns: from a reset, or once the evidence below passes its limit
EST_DKE_KR = _a()         # the evidence for a stiffness error: sum S_k r and S_k S_k, forgotten over
EST_DKE_KK = _a()         # STIFFNESS_EVIDENCE_S, of the innovations net of dR and of a step measured
EST_DKE_STAT = _a()       # its fit (sum S_k r)^2 / (sum S_k^2 sigma_k) at the last block end [sigma^2]
EST_DKE_KEEP = _a()       # the sums' forgetting per tick
EST_DKE_LIMIT = _a()      # dk starts to learn past this fit (estimator.stiffness_evidence_sigma2)
EST_DKE_WARM = _a()       # evidence past this is warm: a step found then may be dk's error (STIFFNESS_WARM_SIGMA2)
EST_DK_RATE = _a()        # how fast dk moves: a mean of |its change| per second [N/m/s], forgotten over 0.1 s
EST_DK_RATE_MAX = _a()    # while dk moves faster than this the CUSUM raises no alarm [N/m/s]
EST_DK_PINNED = _a()      # how long dk has sat on its bound [s]
EST_DK_PIN_S = _a()       # that long on it is a fault (DK_PINNED_S)
EST_DK_BAD = _a()         # dk, once it has sat on its bound that long (the model check reports it), else 0:
                          # |dk| is then the bound it sat on
EST_EXC_LAMBDA = _a()     # the excitation gate's forgetting per tick (1 s)
EST_EXC_X2 = _a()         # its mean x^2 and x'^2, forgotten: x'^2 / x^2 is the scan's frequency^2
EST_EXC_V2 = _a()
EST_EXC_W = _a()          # and the weight they carry (1 - lambda^n): the gate scales x^2's floor by it from a start
EST_EXC_W2_MIN = _a()     # dk learns only while x'^2 >= this x^2 (estimator.stiffness_min_frequency_ratio)
EST_EXC_X2_MIN = _a()     # x^2 counts as at least this: (5 % of the position limit)^2
EST_ACC_N = _a()
EST_ACC_SS = _a()
EST_ACC_SR = _a()
EST_ACC_KK = _a()         # the dk filter's sums: S_k S_k, S_r S_k, S_k r over a block
EST_ACC_RK = _a()
EST_ACC_KR = _a()
EST_ACC_RKW = _a()        # S_r S_k as the dk filter weighs it
EST_SLEW_K = _a()         # how much a tick's current step lowers its weight for dk
EST_V_PREV = _a()
EST_I_PREV = _a()
EST_POSITION = _a()
EST_VELOCITY = _a()
EST_INNOVATION = _a()     # z - H s- with the biases' effect removed: what the model check sees
EST_RESISTANCE = _a()     # kalman: R0 + dR; backemf: the R it integrates with
EST_V_OFFSET = _a()
EST_I_OFFSET = _a()
EST_ALPHA = _a()
EST_R0 = _a()
EST_L = _a()
EST_STIFFNESS = _a()
# -- alpha(x) and k(x) (axes.<name>.nonlinear): the model's polynomials in s = x / x_ref, read at
# the latest estimate each tick (vcmd.estimators.nonlinear) --------------------------------------
EST_NL_ON = _a()          # 1: the axis's model has alpha(x) or k(x)
EST_NL_XREF_INV = _a()    # 1 / reference_excursion_m
EST_NL_S_MAX = _a()       # |s| is clamped here (the position limits): a polynomial is no model far out
EST_NL_A = _a(4)          # alpha(x) = alpha0 (1 + a1 s + a2 s^2 + a3 s^3 + a4 s^4)
EST_NL_K = _a(4)          # the spring force k0 (1 + k1 s + ...) x
EST_ALPHA_X = _a()        # alpha at the latest estimate (alpha0 without a polynomial)
EST_K0 = _a()             # the steady-state gain K
EST_K1 = _a()
EST_K2 = _a()
EST_K3 = _a()
EST_K4 = _a()
# -- a detected force step (track_force): a CUSUM of the innovation finds it, a window of past
# innovations dates it, the filter's sensitivity to a unit step measures it -----------------
#: innovations kept to date a step: its onset is searched this far back [ticks]
STEP_HISTORY = 512
#: dR knows nothing yet while its variance is over this share of its prior (EST_STEP_R_OPEN). At
#: 0.5 a 0.5 N pull 0.75 s into the 5/4 Hz Lissajous was dropped (93 um); a warm coil's false
#: steps come at 1.008 of the prior, before dR has seen any current
R_UNKNOWN_SHARE = 0.9
#: such a step is dropped at its fold if a change of R fits its innovations this well, as a share
#: of the step's own fit (benchmarks/README.md, stop 30)
R_FIT_SHARE = 0.9
EST_HIST = _a(STEP_HISTORY)   # the latest innovations, a ring indexed by EST_HIST_N
EST_HIST_N = _a()             # innovations written so far
EST_HIST_R = _a(STEP_HISTORY) # beside each, S: what a resistance change would have shown there
EST_HIST_W = _a(STEP_HISTORY) # and its weight (low where the current stepped hard)
EST_SIG = _a(STEP_HISTORY)    # S_f(j): the innovation j ticks after a unit step began (design)
EST_VF = _a(5)            # d s / d step, since the step's onset
EST_SF_SS = _a()          # sum S_f^2 and sum S_f r since the onset
EST_SF_SR = _a()
#: a step dated while dR knew nothing (its variance over R_UNKNOWN_SHARE of its prior) is judged
#: at its fold against a change of R over all its innovations: sum S^2 and sum S r since the onset
EST_STEP_R_OPEN = _a()    # 1: that step is being measured
EST_STEP_RR = _a()
EST_STEP_RS = _a()
EST_CUSUM_HI = _a()       # [sigmas]
EST_CUSUM_LO = _a()
EST_CUSUM_DRIFT = _a()
EST_CUSUM_LIMIT = _a()    # 0: no detector
EST_INV_SIGMA = _a()      # 1 / sqrt(innovation variance)
EST_DF_PRIOR = _a()       # innovation variance / the step's prior variance
EST_STEP_N = _a()         # ticks left while a detected step is measured (0: none)
EST_STEP_TICKS = _a()
EST_STEP_BLEND = _a()     # dt / the time constant x takes the measured step through
EST_DF_APPLIED = _a()     # dF as x has taken it so far
EST_STEP_SHARE = _a()     # the step's share of the last innovation, for the dR filter
EST_DR_RATE = _a()        # how fast dR moves: a mean of |its change| per second [ohm/s], forgotten over 0.1 s
EST_DR_RATE_MAX = _a()    # while dR moves faster than this the CUSUM raises no alarm [ohm/s]
EST_DR_RATE_RESET = _a()  # what that rate is presumed to be at a reset [ohm/s] (kalman_reset)
EST_RATE_KEEP = _a()      # that rate's forgetting per block, exp(-block / RATE_FORGET_S)
EST_BLOCK_S = _a()        # a block's length [s]: EST_BLOCK ticks
EST_DF_MAX = _a()         # a step beyond this is no bench's force but a fault [N]
EST_STEP_BAD = _a()       # |dF| of a step beyond it (the model check reports it), else 0
EST_STEP_AGE = _a()       # how many ticks before it was found the step being measured began
EST_STEP_ONSET = _a()     # offline (kalman_run): the sample that step began at
EST_STEP_WARM = _a()      # 1: the step was found while dk's evidence was warm and dk not learning
EST_STEP_DROP = _a()      # 1: that step is let go, not folded (dk started as it was measured, or R fit it: R_OPEN)
EST_STEP_WAITED = _a()    # ticks the step's fold has waited for dk's evidence to cool or start dk
EST_STEP_WAIT_MAX = _a()  # at most this many (STEP_WAIT_S)
EST_STEP_LET_GO = _a()    # ticks a dropped step is still measured while x lets go of it (STEP_LET_GO_S)
#: what the stiffness filter keeps between ticks that a reset zeroes (dk's variance, and whether dk
#: learns from the start, are set there too: kalman_reset)
EST_STIFFNESS_STATE = (EST_DK, EST_DK_APPLIED, EST_DKE_KR, EST_DKE_KK, EST_DKE_STAT, EST_DK_RATE, EST_DK_PINNED,
                       EST_DK_BAD, EST_EXC_X2, EST_EXC_V2, EST_EXC_W)
#: what the force-step detector keeps between ticks besides f: cleared at a reset, and when it is
#: held or restarted (KalmanEstimator.hold_force_steps)
EST_FORCE_STEP_STATE = (EST_STEP_N, EST_DF_APPLIED, EST_STEP_SHARE, EST_STEP_BAD, EST_CUSUM_HI, EST_CUSUM_LO,
                        EST_HIST_N, EST_STEP_WARM, EST_STEP_DROP, EST_STEP_WAITED, EST_STEP_R_OPEN)
#: one model step: Phi00 Phi01 Phi10 Phi11 B00 B01 B10 B11 h h/2 G0 G1 lambda, where G is how a
#: force held over the step moves [x, x'] and lambda what is left of f after it
EST_STEP = _a(13)
EST_TRACK = _a()
EST_TRACK_K = _a()
EST_Q_R = _a()
EST_SIGMA_R = _a()
EST_SIGMA_K = _a()        # what the dk filter takes one innovation's variance to be
EST_BLOCK = _a()
EST_DT = _a()             # the nominal period
EST_AMP_ON = _a()         # 1: the amplifier's response is modelled inside a tick (AmplifierConfig)
EST_AMP_I = _a()          # the model's current at the last sample [A]
EST_AMP_D = _a()          # and its di/dt there [A/s]
EST_AMP_CORR = _a()       # L (trapezoid of di/dt - the change of i) over the last tick [V s]
EST_AMP_DI = _a()         # the model's change of current over the last tick [A]
EST_AMP_COEF = _a(6)      # [i, i'](n) = [[c0, c1], [c2, c3]] [i, i'](n-1) + [c4, c5] u(n-1)
# -- the motion check: does the back-EMF show the motion the estimate makes? The measured motion
# per tick y (eq. 3 with the tracked R) regressed on the estimate's motion m and on R's regressor
# c, with exponential forgetting; a, the share of m that y shows, is 1 on a healthy stage and 0 on
# a stuck one (docs/faults.md, "The motion check") ----------------------------------------------
EST_MV_LAMBDA = _a()      # the forgetting factor per tick, exp(-dt / protection.motion_check_s); 0: off
EST_MV_EVERY = _a()       # the verdict is taken every this many ticks
EST_MV_FRACTION = _a()    # a stage showing less than this share of m is not moving as modelled
EST_MV_M2_MIN = _a()      # no verdict while the mean m^2 is under this: (slowest velocity x dt)^2
EST_MV_MM = _a()          # sum m m, m c, c c, y m, y c, y y and the ticks' weight, forgetting
EST_MV_MC = _a()
EST_MV_CC = _a()
EST_MV_YM = _a()
EST_MV_YC = _a()
EST_MV_YY = _a()
EST_MV_N = _a()
EST_MV_COUNT = _a()       # ticks since the last verdict
EST_MV_A = _a()           # the last verdict: the share a, and (fraction - a) / its standard error
EST_MV_Z = _a()           # (the least of the last three verdicts' z, which the model check reads)
EST_MV_Z1 = _a()          # the last two verdicts' z
EST_MV_Z2 = _a()
#: what the motion check keeps between ticks: cleared at a reset, after an excitation, and while
#: the estimate hardly moves
EST_MOTION_STATE = (EST_MV_MM, EST_MV_MC, EST_MV_CC, EST_MV_YM, EST_MV_YC, EST_MV_YY, EST_MV_N, EST_MV_COUNT,
                    EST_MV_A, EST_MV_Z, EST_MV_Z1, EST_MV_Z2)
#: the estimator's part of an axis block
EST_FIELDS = range(EST_KIND, EST_MV_Z2 + 1)
# -- PID -------------------------------------------------------------------------------------
PID_P = _a()
PID_I = _a()
PID_D = _a()
PID_LAST = _a()
PID_KP = _a()
PID_KI = _a()
PID_KD = _a()
PID_DT = _a()
PID_BETA = _a()
PID_ILIM = _a()
PID_FIELDS = range(PID_P, PID_ILIM + 1)
# -- the axis: what the tick reads and leaves ------------------------------------------------
AX_ENABLED = _a()
AX_XHAT = _a()
AX_R = _a()
AX_U = _a()
AX_OPEN_LOOP = _a()       # 1: an excitation drives the current (U_EXC, set by Python)
AX_U_EXC = _a()
AX_FF_ON = _a()
AX_FF_M = _a()
AX_FF_C = _a()
AX_FF_K = _a()
AX_I_MAX = _a()
AX_X_LOW = _a()
AX_X_HIGH = _a()
AX_FOLLOW = _a()
AX_V_RANGE = _a()
AX_I_RANGE = _a()
AX_SENSE_AT = _a()        # where in ws this axis's v, i, x are
AX_DRIVE_AT = _a()        # where in ws its current command goes
AX_U_OLD = _a()           # the command written the tick before the last (what a delayed drive holds)
AX_DELAYED = _a()         # 1: the drive acts on a command a tick late (Driver.command_delay_ticks)
# -- protections (docs/faults.md) ------------------------------------------------------------
PR_MC_GAIN = _a()
PR_MC_MISS = _a()
PR_MC_SLEW = _a()
PR_MC_LIMIT = _a()
PR_MC_ARMED = _a()
PR_MC = _a()
PR_I2T_GAIN = _a()
PR_I2T_LIMIT = _a()
PR_I2T = _a()
PR_V_MAX = _a()
PR_FROZEN_TICKS = _a()
PR_FROZEN_N = _a()
PR_LAST_V = _a()
PR_LAST_I = _a()
PR_MV_LIMIT = _a()        # the motion check trips past this z (inf: off, as during an excitation)
PR_MV_ARMED = _a()        # what PR_MV_LIMIT goes back to after an excitation
PR_AMP_MISS = _a()        # the amplifier check: |i - model| beyond MISS + FRAC |model| ...
PR_AMP_FRAC = _a()
PR_AMP_TICKS = _a()       # ... on this many ticks in a row latches (0: no check)
PR_AMP_N = _a()           # ticks in a row so far
PR_AMP_SUPPLY = _a()      # the amplifier's supply [V] (0: not known)
PR_AMP_PEAK = _a()        # the modelled current's recent peak |model| [A], decaying by PR_AMP_DECAY a tick
PR_AMP_DECAY = _a()
# -- the disabled readings' windows (offsets, and whether the stage is at rest) --------------
RW_N = _a()
RW_V = _a()
RW_I = _a()
RW_V2 = _a()
RW_TICKS = _a()
RW_OK = _a()              # 1: WIN_* hold the latest complete window
RW_WIN_N = _a()
RW_WIN_V = _a()
RW_WIN_I = _a()
RW_WIN_V2 = _a()
# -- the reference: a shape the kernel evaluates, or r, r', r'' given by Python ---------------
TR_KIND = _a()
TR_START = _a()
TR_P0 = _a()
TR_RAMP = _a()
TR_PARAMS = _a(8)
TR_EXT = _a(3)            # TR_KIND == SHAPE_EXTERNAL: r, r', r'' for this tick
# -- latched faults of this axis, by FaultCause.code -----------------------------------------
LATCH = _a(32)
AXIS_BLOCK = _a.n

# the controller's workspace header
_h = _Counter()
WS_NAXES = _h()
WS_CMD_AT = _h()          # the command slots of every device: one run of floats
WS_CMD_N = _h()
WS_EVENTS = _h()          # faults found in the last tick
MAX_EVENTS = 16
EVENT_SIZE = 4            # axis, cause code, two values for the message
WS_EVENT0 = _h(MAX_EVENTS * EVENT_SIZE)
WS_HEADER = _h.n

# the telemetry row is vcmd.row's layout, the one the ring, the recording and the daemon read

# trajectory shapes (vcmd.trajectory tags each Shape with its kind and parameters)
SHAPE_EXTERNAL = 0        # evaluated in Python, given in TR_EXT
SHAPE_CONST = 1
SHAPE_SINE = 2
SHAPE_TRIANGLE = 3
SHAPE_SQUARE = 4
SHAPE_STEP = 5
SHAPE_RASTER = 6

# -- the simulator: one workspace per sim device ---------------------------------------------
_p = _Counter()
PL_X = _p()               # state [x, x', i, z, w]
PL_XD = _p()
PL_I = _p()
PL_Z = _p()
PL_W = _p()
PL_V = _p()               # the coil voltage, clipped at the supply
PL_RES = _p()             # the coil's present resistance
PL_TEMP = _p()            # temperature rise [K]
PL_DISC_R = _p()          # the resistance the matrices were made for
PL_REDISC = _p()          # 1: the resistance has moved; Python rediscretises before the next step
PL_KP = _p()
PL_KI = _p()
PL_SUPPLY = _p()
PL_HEATS = _p()
PL_R_COLD = _p()
PL_R_TH = _p()            # thermal resistance [K/W]
PL_TAU_TH = _p()
PL_TEMPCO = _p()
PL_DT = _p()
PL_REDISC_TOL = _p()
PL_COEF = _p(30)          # the unclipped step (hal/plant.py _linear_coefficients)
PL_CLIP = _p(40)          # the clipped step: Phi 5x5 then Gamma 5x3, row-major
PL_STEPS = _p()           # steps done: the tick the next step starts at
# the nonlinear path (kernel/plant_rk4.py): a channel with a bench imperfection on
PL_NONLIN = _p()          # 1: RK4 substeps of the extended state, not the exact linear step
PL_NSUB = _p()            # RK4 substeps per tick
PL_I2 = _p()              # extended state: the eddy branch's current (through L2)
PL_X2 = _p()              # the coil body's position and velocity (parasitic mode)
PL_XD2 = _p()
PL_MASS = _p()            # the stage's present mass (without the coil body, with the payload)
PL_M2 = _p()              # the coil body's mass; 0: one rigid body
PL_K2 = _p()
PL_C2 = _p()
PL_K0 = _p()
PL_C = _p()
PL_ALPHA0 = _p()
PL_L = _p()
PL_R2 = _p()
PL_R2_L2 = _p()           # R2 / L2; 0 with no eddy branch
PL_WC = _p()
PL_XREF_INV = _p()        # 1 / the polynomials' reference excursion
PL_A_POLY = _p(4)         # alpha(x) / alpha0 - 1 = c1 s + c2 s^2 + c3 s^3 + c4 s^4, s = x / x_ref
PL_K_POLY = _p(4)         # k(x) / k0 - 1 likewise
PL_MAG_TC = _p()          # the magnet: alpha scaled by (1 + tc Tm)
PL_MAG_TEMP = _p()        # its temperature rise [K]
PL_MAG_TAU = _p()
PL_MAG_COUPLING = _p()
PL_PAYLOAD_N = _p()
PL_PAYLOAD_ROOM = 4       # payload changes per channel (hal/plant_config.py MAX_PAYLOAD)
PL_PAYLOAD = _p(2 * PL_PAYLOAD_ROOM)    # (start tick, mass added) per payload change
# disturbance forces, evaluated by sim_step (kernel/plant.py) before the plant steps
PL_DIST_N = _p()
DIST_WORDS = 9            # kind, start tick, end tick, force, dt / rise, a, b, filter state 1, 2
DIST_STEP, DIST_RAMP, DIST_NOISE = 1.0, 2.0, 3.0
PL_DIST_ROOM = 8          # disturbances per channel (hal/plant_config.py MAX_DISTURBANCES)
PL_DIST = _p(DIST_WORDS * PL_DIST_ROOM)
PLANT_BLOCK = _p.n

_s = _Counter()
SIM_N = _s()              # channels
SIM_TICKS = _s()
SIM_AT = _s()             # where in the noise buffer the next draw is
SIM_FILLED = _s()         # how much of the noise buffer holds draws
SIM_ENABLED = _s()
SIM_LSB_V = _s()
SIM_LSB_I = _s()
SIM_NOISE_V = _s()
SIM_NOISE_I = _s()
SIM_OFFSET_V = _s()
SIM_OFFSET_I = _s()
SIM_RANGE_V = _s()
SIM_RANGE_I = _s()
SIM_VIB_A = _s()
SIM_VIB_B = _s()
SIM_PAIR_X = _s()         # -1: no XY coupling
SIM_PAIR_Y = _s()
SIM_COUPLING = _s()
SIM_DISTURBED = _s()      # 1: a channel has disturbances (PL_DIST)
SIM_HEADER = _s.n
#: per channel after the header: command, external force, vibration state, scratch force
SIM_CMD, SIM_FORCE, SIM_VIB, SIM_SCRATCH = range(4)
SIM_CHANNEL_WORDS = 4
#: the noise stream is cut in blocks of NOISE_BLOCK draws; a sample that would straddle two
#: jumps to the next block's start (the rest of the block is left unused)
NOISE_BLOCK = 8192


def sim_size(channels: int) -> int:
    """Floats in a sim workspace: header, per-channel words, samples, plants."""
    return SIM_HEADER + SIM_CHANNEL_WORDS * channels + 3 * channels + PLANT_BLOCK * channels


def sim_sample_at(channels: int) -> int:
    return SIM_HEADER + SIM_CHANNEL_WORDS * channels


def sim_plant_at(channels: int, k: int) -> int:
    return sim_sample_at(channels) + 3 * channels + PLANT_BLOCK * k


def axis_base(k: int) -> int:
    return WS_HEADER + k * AXIS_BLOCK
