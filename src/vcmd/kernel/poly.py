"""The one polynomial the plant and the model share: alpha(x) and k(x) as relative scales."""

from __future__ import annotations

from . import kernel
from .layout import EST_NL_A, EST_NL_K, EST_NL_S_MAX, EST_NL_XREF_INV


@kernel
def poly_scale(arr, at, s):
    """``1 + c1 s + c2 s^2 + c3 s^3 + c4 s^4`` (Horner) from the four coefficients at ``arr[at:]``."""
    return 1.0 + s * (arr[at] + s * (arr[at + 1] + s * (arr[at + 2] + s * arr[at + 3])))


@kernel
def model_scales(ws, b, x):
    """The axis model's alpha(x)/alpha0 and k(x)/k0 at ``x`` (axes.<name>.nonlinear), with
    ``s = x / x_ref`` clamped at the position limits: outside them a fitted polynomial means
    nothing. The estimator reads them at its estimate, the feedforward at the reference."""
    s_max = ws[b + EST_NL_S_MAX]
    s = x * ws[b + EST_NL_XREF_INV]
    s = s_max if s > s_max else (-s_max if s < -s_max else s)
    return poly_scale(ws, b + EST_NL_A, s), poly_scale(ws, b + EST_NL_K, s)
