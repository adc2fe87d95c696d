"""Position estimators: ``kalman`` (the default) and ``backemf`` (the paper's eq. 3).

Both take one ``(v, i)`` sample per tick through ``update()`` and return the
position in metres; both accept converter offsets measured with the
amplifier disabled through ``set_offsets()``.
"""

from __future__ import annotations

from ..config import AxisConfig
from . import nonlinear
from .backemf import BackEmfEstimator
from .kalman import KalmanEstimator


def make_estimator(axis: AxisConfig, dt: float, voltage_noise_v: float, current_noise_a: float):
    """Build the estimator an axis config asks for, tuned from its converters' noise."""
    est = axis.estimator
    if est.voltage_noise_v is not None:
        voltage_noise_v = est.voltage_noise_v
    if est.current_noise_a is not None:
        current_noise_a = est.current_noise_a
    travel_m = max(abs(axis.limits.position_m[0]), abs(axis.limits.position_m[1]))
    if est.kind == "backemf":
        built = BackEmfEstimator(axis.coil, dt, axis.amplifier)
    else:
        built = KalmanEstimator(axis.coil, axis.stage, est, dt, voltage_noise_v, current_noise_a, axis.amplifier,
                                axis.protection.inductance_error(1.0 / dt))
        built.set_travel(travel_m)
    nonlinear.install(built._ws, built._b, axis.nonlinear, travel_m)
    return built


__all__ = ["BackEmfEstimator", "KalmanEstimator", "make_estimator"]
