"""Small dense linear algebra for the laws, without numpy.linalg's per-call wrapper overhead.

numpy.linalg.solve / eigvalsh spend ~3 µs per call checking arguments and entering an errstate
before reaching LAPACK, which is most of their cost on the 2×2…7×7 matrices of a control cycle.
These helpers call the same LAPACK gufuncs directly (identical results, bit for bit) when numpy
exposes them, and fall back to the public functions otherwise.

They neither raise nor warn by themselves on a singular or non-finite input only when called
inside ``with quiet():`` (one errstate for a whole law); the result then holds NaN/inf, and the
caller checks its final result for finiteness once.
"""
from __future__ import annotations

import numpy as np

try:  # the gufuncs behind numpy.linalg (present in numpy 1.x and 2.x)
    from numpy.linalg import _umath_linalg as _ul

    _ul.solve(np.eye(2), np.eye(2))
    _ul.eigvalsh_lo(np.eye(2))
except Exception:  # pragma: no cover - depends on the numpy build
    _ul = None


def quiet() -> np.errstate:
    """The floating-point error state under which the helpers return NaN instead of warning."""
    return np.errstate(invalid="ignore", divide="ignore", over="ignore")


def smallest_eigenvalue_sym(A: np.ndarray) -> float:
    """The smallest eigenvalue of the symmetric matrix A (lower triangle used); NaN if A is not
    finite."""
    if _ul is None:  # numpy without the private gufuncs (tested by monkeypatching)
        try:
            return float(np.linalg.eigvalsh(A)[0])
        except np.linalg.LinAlgError:
            return float("nan")
    return float(_ul.eigvalsh_lo(A)[0])


def solve(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """X with A X = B for B (k, r); non-finite entries when A is singular (no exception)."""
    if _ul is None:  # numpy without the private gufuncs (tested by monkeypatching)
        try:
            return np.linalg.solve(A, B)
        except np.linalg.LinAlgError:
            return np.full(np.shape(B), np.nan)
    return _ul.solve(A, B)
