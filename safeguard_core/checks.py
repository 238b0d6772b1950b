"""Validation at the edges: turn user data into float64 arrays or raise one clear ``InputError``.

Every function takes the *name* of the value so the message says where it came from, what was expected
and what arrived.
"""
from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from .errors import InputError

SYMMETRY_TOL = 1e-9
PSD_TOL = 1e-10


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def as_array(name: str, value: Any, shape: Sequence[int | None] | None = None) -> np.ndarray:
    """Convert ``value`` to a finite float64 array; ``None`` in ``shape`` matches any length."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected numbers, got {_describe(value)}") from None
    if shape is not None:
        ok = arr.ndim == len(shape) and all(s is None or s == a for s, a in zip(shape, arr.shape))
        if not ok:
            want = "(" + ", ".join("any" if s is None else str(s) for s in shape) + ")"
            raise InputError(f"{name}: expected shape {want}, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity in {_describe(value)}")
    return arr


def as_vector(name: str, value: Any, n: int | None = None) -> np.ndarray:
    """A finite 1-D vector of length ``n`` (a scalar is broadcast when ``n`` is given)."""
    arr = np.asarray(value, dtype=float) if np.isscalar(value) and n is not None else value
    if np.isscalar(value) and n is not None:
        arr = np.full(n, float(value))
    return as_array(name, arr, (n,))


def as_nonnegative(name: str, value: Any, n: int | None = None) -> np.ndarray:
    """A finite vector with every entry >= 0 (bias bounds, radii)."""
    arr = as_vector(name, value, n)
    if np.any(arr < 0):
        raise InputError(f"{name}: expected non-negative entries, got {arr.tolist()}")
    return arr


def as_positive_scalar(name: str, value: Any) -> float:
    arr = as_array(name, value, ())
    if not arr > 0:
        raise InputError(f"{name}: expected a positive number, got {float(arr)}")
    return float(arr)


def as_covariance(name: str, value: Any, n: int | None = None, *, positive_definite: bool = False) -> np.ndarray:
    """A symmetric PSD (or PD) ``n x n`` matrix; a 1-D list is read as its diagonal."""
    arr = np.asarray(value, dtype=float) if not isinstance(value, np.ndarray) else value
    try:
        arr = np.asarray(arr, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"{name}: expected a covariance matrix, got {_describe(value)}") from None
    if arr.ndim == 1:
        arr = np.diag(arr)
    arr = as_array(name, arr, (n, n) if n is not None else (None, None))
    if arr.shape[0] != arr.shape[1]:
        raise InputError(f"{name}: expected a square matrix, got shape {arr.shape}")
    return check_covariance(name, arr, positive_definite=positive_definite)


def check_covariance(name: str, arr: np.ndarray, *, positive_definite: bool = False) -> np.ndarray:
    """Check a batch ``(..., n, n)`` of covariances for finiteness, symmetry and PSD-ness."""
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")
    scale = max(1.0, float(np.max(np.abs(arr)))) if arr.size else 1.0
    asym = float(np.max(np.abs(arr - np.swapaxes(arr, -1, -2)))) if arr.size else 0.0
    if asym > SYMMETRY_TOL * scale:
        raise InputError(f"{name}: expected a symmetric matrix, got asymmetry {asym:.3g}")
    if arr.size:
        low = float(np.min(np.linalg.eigvalsh(arr)))
        if positive_definite and low <= 0:
            raise InputError(f"{name}: expected a positive definite matrix, got smallest eigenvalue {low:.3g}")
        if low < -PSD_TOL * scale:
            raise InputError(f"{name}: expected a positive semi-definite matrix, got eigenvalue {low:.3g}")
    return arr


def check_last_dim(name: str, arr: np.ndarray, n: int) -> np.ndarray:
    """Check a batched array's trailing dimension (``(..., n)``) and finiteness."""
    arr = np.asarray(arr, dtype=float)
    if arr.ndim < 1 or arr.shape[-1] != n:
        raise InputError(f"{name}: expected shape (..., {n}), got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise InputError(f"{name}: expected finite numbers, got NaN or infinity")
    return arr
