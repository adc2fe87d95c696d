"""``backemf``: the paper's eq. 3, done right.

    x(t) = (1/alpha) [ integral (v - R i) dt - L (i(t) - i(0)) ]

The voltage drop is integrated with the trapezoid rule; the inductive term
integrates exactly, so the current is never differentiated. It is exact
only with perfect converters and a perfectly known, constant R: every error
in either integrates into drift (docs/architecture.md). It is kept as the paper's
method, as a baseline, and for stages without a spring.

The per-tick step is compiled (:func:`vcmd.kernel.estimator.backemf_update`); this class is
its Python face over an axis block (:mod:`vcmd.kernel.views`).
"""

from __future__ import annotations

from ..config import AmplifierConfig, CoilConfig
from ..kernel import layout as L
from ..kernel.estimator import KIND_BACKEMF, backemf_reset, backemf_update
from ..kernel.views import KernelState, flag, scalar
from . import amplifier as amplifier_model


class BackEmfEstimator(KernelState):
    kind = "backemf"

    position = scalar(L.EST_POSITION)
    velocity = scalar(L.EST_VELOCITY)
    innovation = scalar(L.EST_INNOVATION)
    resistance_ohm = scalar(L.EST_RESISTANCE)
    v_offset = scalar(L.EST_V_OFFSET)
    i_offset = scalar(L.EST_I_OFFSET)
    v_prev = scalar(L.EST_V_PREV)
    i_prev = scalar(L.EST_I_PREV)
    started = flag(L.EST_STARTED)
    models_amplifier = flag(L.EST_AMP_ON, "whether the amplifier's slew inside a tick is modelled")
    dt = scalar(L.EST_STEP + 8, "the interval the next sample is integrated over [s]")
    alpha = scalar(L.EST_ALPHA)
    inductance = scalar(L.EST_L)

    def __init__(self, coil: CoilConfig, dt: float, amplifier: AmplifierConfig | None = None):
        super().__init__()
        self._ws[L.EST_KIND] = KIND_BACKEMF
        self._ws[L.EST_DT] = dt
        self._amp_steps = amplifier_model.install(self._ws, 0, amplifier, dt)
        self.dt = dt
        self.alpha = coil.force_constant_n_per_a
        self._ws[self._b + L.EST_ALPHA_X] = self.alpha   # (alpha at the estimate: nonlinear_at, with a polynomial)
        self.resistance_ohm = coil.resistance_ohm
        self.inductance = coil.inductance_h

    def reset(self, v: float, i: float, x0: float | None = None) -> None:
        backemf_reset(self._ws, self._b, float(v), float(i), 0.0 if x0 is None else float(x0), x0 is not None)

    def set_offsets(self, voltage_v: float, current_a: float) -> None:
        self.v_offset, self.i_offset = voltage_v, current_a

    def set_interval(self, h: float) -> None:
        """Integrate the next samples over ``h`` s instead of dt (a late tick's sample is late;
        see :meth:`KalmanEstimator.set_interval`)."""
        self.dt = h
        self._amp_steps.put_interval(self._ws, self._b, h)

    def update(self, v: float, i: float, u_prev: float | None = None) -> float:
        """Fold in one sample (``u_prev``: the command held till it, for the amplifier model)."""
        amplifier_model.advance(self, u_prev)
        return backemf_update(self._ws, self._b, float(v), float(i))
