"""alpha(x) and k(x) into an estimator's kernel block: where the axes' model is not linear.

A voice coil's force constant falls off as the coil leaves the magnet's gap, and a flexure
stiffens as it bends; a loudspeaker's Bl(x) and Kms(x). Commissioning measures both as
polynomials (``vcmd identify --test nonlinear``, docs/commissioning.md) and
``axes.<name>.nonlinear`` holds them. The kernel reads them at the latest estimate every tick
(:func:`vcmd.kernel.estimator.nonlinear_at`) and at the reference for the feedforward
(:func:`vcmd.kernel.tick.feedforward`), both through :func:`vcmd.kernel.poly.model_scales`;
this module only writes them where those read.
"""

from __future__ import annotations

import numpy as np

from ..config import MAX_COEFFICIENTS, NonlinearConfig, padded_coefficients
from ..kernel import layout as L


def install(ws: np.ndarray, b: int, model: NonlinearConfig, travel_m: float) -> None:
    """Write the polynomials (or their absence) into the block at ``b``; ``travel_m`` (the larger
    position limit) is where ``s`` is clamped."""
    ws[b + L.EST_NL_A:b + L.EST_NL_A + MAX_COEFFICIENTS] = padded_coefficients(model.force_constant_coefficients)
    ws[b + L.EST_NL_K:b + L.EST_NL_K + MAX_COEFFICIENTS] = padded_coefficients(model.stiffness_coefficients)
    ws[b + L.EST_NL_XREF_INV] = 1.0 / model.reference_excursion_m
    ws[b + L.EST_NL_S_MAX] = travel_m / model.reference_excursion_m
    ws[b + L.EST_NL_ON] = 0.0 if model.is_linear else 1.0
