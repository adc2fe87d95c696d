"""The one polynomial the plant and the model share: alpha(x) and k(x) as relative scales."""

from __future__ import annotations

from . import kernel


@kernel
def poly_scale(arr, at, s):
    """``1 + c1 s + c2 s^2 + c3 s^3 + c4 s^4`` (Horner) from the four coefficients at ``arr[at:]``."""
    return 1.0 + s * (arr[at] + s * (arr[at + 1] + s * (arr[at + 2] + s * arr[at + 3])))
