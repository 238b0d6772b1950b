"""Validation at the edges: turn user data into float64 arrays or raise one clear ``InputError``.

Every function takes the *name* of the value so the message says where it came from, what was expected
and what arrived. What counts as "numbers": Python ``int``/``float`` and numpy integer/float scalars, and
(nested) lists/tuples or numpy arrays of them. Strings (also ``"3"``), booleans, ``None``, tables, dates,
ragged nesting and absurdly long lists are rejected *before* numpy sees them, so nothing is coerced and no
conversion allocates more than the data itself. Magnitudes are bounded by :data:`MAX_MAGNITUDE`: beyond it,
squaring (covariances, norms) overflows float64 and the analysis would print NaN instead of failing.
"""

from __future__ import annotations

import numbers
from typing import Any, Mapping, Sequence

import numpy as np

from .errors import InputError

SYMMETRY_TOL = 1e-9
PSD_TOL = 1e-10
#: Largest magnitude a parameter may have: its square (and a few products) must stay finite in float64.
MAX_MAGNITUDE = 1e150
#: Most entries one parameter array may hold (a backstop; shapes are checked before any conversion).
MAX_ENTRIES = 10_000_000
#: Most entries a 1-D diagonal may have when the matrix size is not prescribed (``n x n`` is allocated).
MAX_DIAGONAL = 10_000


def _describe(value: Any) -> str:
    if isinstance(value, np.ndarray):
        return f"an array of shape {value.shape}"
    if isinstance(value, (list, tuple)) and len(value) > 8:
        return f"a list of {len(value)} entries"
    try:
        text = repr(value)
    except Exception:  # noqa: BLE001 - a broken __repr__ must not hide the real message
        text = f"a {type(value).__name__}"
    text = " ".join(text.split())  # one line, whatever the value
    return text if len(text) <= 60 else text[:57] + "..."


def is_number(value: Any) -> bool:
    """A real number that is not a bool (``True`` is an ``int`` in Python; it is never a parameter value)."""
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _structure(name: str, value: Any) -> tuple[tuple[int, ...], list[Any]]:
    """Shape and leaves of nested lists/tuples; raises on ragged rows or too many entries (leaves unchecked)."""
    shape: list[int] = []
    level: list[Any] = [value]
    count = 1
    while level and isinstance(level[0], (list, tuple)):
        n = len(level[0])
        for item in level:
            if not isinstance(item, (list, tuple)):
                raise InputError(
                    f"{name}: expected a rectangular array of numbers, got a number where a list "
                    f"belongs in {_describe(value)}"
                )
            if len(item) != n:
                lengths = sorted({len(x) for x in level})
                raise InputError(
                    f"{name}: expected rows of equal length, got ragged rows (lengths "
                    f"{', '.join(map(str, lengths[:6]))}) in {_describe(value)}"
                )
        count *= n
        if count > MAX_ENTRIES:
            raise InputError(f"{name}: expected at most {MAX_ENTRIES} numbers, got {count}")
        shape.append(n)
        level = [x for item in level for x in item]
    return tuple(shape), level


def _check_leaves(name: str, value: Any, leaves: list[Any]) -> None:
    for item in leaves:
        if isinstance(item, (list, tuple)):  # a list next to numbers at the same depth
            raise InputError(
                f"{name}: expected a rectangular array of numbers, got a list where a number "
                f"belongs in {_describe(value)}"
            )
        if not is_number(item):
            where = "" if item is value else f" in {_describe(value)}"
            raise InputError(f"{name}: expected numbers, got {_describe(item)}{where}")


def _shape(name: str, value: Any) -> tuple[tuple[int, ...], list[Any] | None]:
    """``(shape, leaves to check)`` without converting ``value``; ``leaves`` is None when nothing is left to check."""
    if isinstance(value, np.ndarray):
        if value.dtype.kind not in "iuf":
            raise InputError(f"{name}: expected numbers, got an array of {value.dtype} values")
        if value.size > MAX_ENTRIES:
            raise InputError(f"{name}: expected at most {MAX_ENTRIES} numbers, got {value.size}")
        return value.shape, None
    if is_number(value):
        return (), None
    if isinstance(value, (list, tuple)):
        return _structure(name, value)
    raise InputError(f"{name}: expected numbers, got {_describe(value)}")


def shape_of(name: str, value: Any) -> tuple[int, ...]:
    """The shape ``value`` would have as an array, found without converting it (raises like :func:`as_array`)."""
    shape, leaves = _shape(name, value)
    if leaves is not None:
        _check_leaves(name, value, leaves)
    return shape


def _to_float(name: str, value: Any, checked: bool = False) -> np.ndarray:
    if not checked:
        shape_of(name, value)  # type, raggedness and size first: numpy never sees junk
    try:
        return np.asarray(value, dtype=float)
    except OverflowError:
        raise InputError(
            f"{name}: expected numbers of magnitude at most {MAX_MAGNITUDE:g}, got an integer too large for a float"
        ) from None
    except (TypeError, ValueError):  # pragma: no cover - shape_of admits only numbers
        raise InputError(f"{name}: expected numbers, got {_describe(value)}") from None


def _want(shape: Sequence[int | None]) -> str:
    return "(" + ", ".join("any" if s is None else str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def _shape_ok(got: tuple[int, ...], shape: Sequence[int | None]) -> bool:
    return len(got) == len(shape) and all(s is None or s == a for s, a in zip(shape, got))


def as_tables(name: str, value: Any, keys: Sequence[str], build: Any, built: type | tuple[type, ...] = ()) -> tuple:
    """A list parameter of tables with exactly ``keys`` (e.g. a sensor's bias regions), each turned into an object by
    ``build(spec, where)`` (``where`` = ``"name[i]"``); items already of type ``built`` pass as they are. One-line
    ``InputError`` naming the item for anything else."""
    listed = "{" + ", ".join(keys) + "}"
    if not isinstance(value, (list, tuple)):
        raise InputError(f"{name}: expected a list of tables {listed}, got {value!r}")
    want, out = set(keys), []
    for i, spec in enumerate(value):
        where = f"{name}[{i}]"
        if built and isinstance(spec, built):
            out.append(spec)
            continue
        if not isinstance(spec, Mapping):
            raise InputError(f"{where}: expected a table {listed}, got {spec!r}")
        unknown, missing = sorted(set(spec) - want), sorted(want - set(spec))
        if unknown or missing:
            raise InputError(
                f"{where}: expected keys {', '.join(keys)}; unknown {unknown or 'none'}, missing {missing or 'none'}"
            )
        out.append(build(spec, where))
    return tuple(out)


def check_finite(name: str, arr: np.ndarray, value: Any = None, max_abs: float = MAX_MAGNITUDE) -> np.ndarray:
    """Raise unless every entry of ``arr`` is finite with magnitude at most ``max_abs``."""
    if not np.all(np.isfinite(arr)):
        raise InputError(
            f"{name}: expected finite numbers, got NaN or infinity in {_describe(arr if value is None else value)}"
        )
    if arr.size and float(np.max(np.abs(arr))) > max_abs:
        raise InputError(
            f"{name}: expected numbers of magnitude at most {max_abs:g}, got {float(np.max(np.abs(arr))):g}"
        )
    return arr


def as_array(name: str, value: Any, shape: Sequence[int | None] | None = None) -> np.ndarray:
    """Convert ``value`` to a finite float64 array; ``None`` in ``shape`` matches any length.

    The shape is checked before the data are converted; entries must be numbers (not strings or bools)
    of magnitude at most :data:`MAX_MAGNITUDE`."""
    got, leaves = _shape(name, value)
    if shape is not None and not _shape_ok(tuple(got), shape):
        raise InputError(f"{name}: expected shape {_want(shape)}, got shape {tuple(got)}")
    if leaves is not None:
        _check_leaves(name, value, leaves)
    return check_finite(name, _to_float(name, value, checked=True), value)


def as_vector(name: str, value: Any, n: int | None = None) -> np.ndarray:
    """A finite 1-D vector of length ``n`` (a scalar is broadcast when ``n`` is given)."""
    if n is not None and is_number(value):
        return as_array(name, np.full(n, float(check_finite(name, _to_float(name, value), value))), (n,))
    return as_array(name, value, (n,))


def as_nonnegative(name: str, value: Any, n: int | None = None) -> np.ndarray:
    """A finite vector with every entry >= 0 (bias bounds, radii)."""
    arr = as_vector(name, value, n)
    if np.any(arr < 0):
        raise InputError(f"{name}: expected non-negative entries, got {_describe(arr.tolist())}")
    return arr


def as_positive_scalar(name: str, value: Any) -> float:
    """A finite number > 0 (not a string, not a bool)."""
    if not is_number(value) and not (isinstance(value, np.ndarray) and value.shape == ()):
        raise InputError(f"{name}: expected a positive number, got {_describe(value)}")
    arr = as_array(name, value, ())
    if not arr > 0:
        raise InputError(f"{name}: expected a positive number, got {float(arr):g}")
    return float(arr)


def as_int(name: str, value: Any, low: int | None = None, high: int | None = None) -> int:
    """An integer (a Python or numpy int, not a bool, float or string) within ``[low, high]``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
        raise InputError(f"{name}: expected an integer, got {_describe(value)}")
    v = int(value)
    if (low is not None and v < low) or (high is not None and v > high):
        want = (
            f"an integer in [{low}, {high}]"
            if low is not None and high is not None
            else f"an integer >= {low}"
            if low is not None
            else f"an integer <= {high}"
        )
        raise InputError(f"{name}: expected {want}, got {v}")
    return v


def as_covariance(name: str, value: Any, n: int | None = None, *, positive_definite: bool = False) -> np.ndarray:
    """A symmetric PSD (or PD) ``n x n`` matrix; a 1-D list is read as its diagonal.

    The length of a diagonal is checked against ``n`` (or :data:`MAX_DIAGONAL`) before the matrix is made."""
    got = tuple(_shape(name, value)[0])  # the shape first: a long 1-D list never reaches np.diag
    want = (
        f"expected shape ({n}, {n}) or its diagonal ({n},)"
        if n is not None
        else "expected a square matrix or its diagonal"
    )
    if len(got) == 1:
        if n is not None and got[0] != n:
            raise InputError(f"{name}: {want}, got shape {got}")
        if got[0] > MAX_DIAGONAL:
            raise InputError(f"{name}: expected at most {MAX_DIAGONAL} diagonal entries, got {got[0]}")
        arr = np.diag(as_array(name, value, (got[0],)))
    elif len(got) == 2:
        if (n is not None and got != (n, n)) or got[0] != got[1]:
            raise InputError(f"{name}: {want}, got shape {got}")
        arr = as_array(name, value, (None, None))
    else:
        raise InputError(f"{name}: {want}, got shape {got}")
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


#: Working memory a batch of rollouts may claim (the estimate of :func:`check_rollouts`); more is refused up front
#: with one line instead of a ``MemoryError`` (or the machine's OOM killer) halfway through.
MEMORY_LIMIT = 8 * 2**30


def rollout_bytes(steps: int, n_x: int, n_u: int, n_z: int) -> int:
    """Estimated peak bytes of one simulated rollout of ``steps`` steps (states, estimates, inputs, measurements,
    biases per step and the filter covariance), with a factor 2 for temporaries; measured ~1.3 on the rover."""
    return 8 * (2 * (steps + 1) * (2 * n_x + n_u + 2 * n_z) + 8 * n_x * n_x)


def check_rollouts(name: str, n: Any, steps: int, dynamics: Any, sensor: Any, limit: float = MEMORY_LIMIT) -> int:
    """An integer ``n >= 1`` of rollouts whose storage (``steps`` steps each) fits in ``limit`` bytes."""
    n = as_int(name, n, low=1)
    each = rollout_bytes(int(steps), int(dynamics.n_x), int(dynamics.n_u), int(sensor.n_z))
    most = max(1, int(limit // each))
    if n > most:
        raise InputError(
            f"{name}: expected at most {most} rollouts of {int(steps)} steps (the {_gib(limit)} "
            f"working-memory limit), got {n}"
        )
    return n


def _gib(n: float) -> str:
    return f"{n / 2**30:g} GiB"


def readonly_copy(a: Any) -> np.ndarray:
    """A private read-only float64 copy: for values handed to plugins or kept after a check, so that a plugin
    writing into them gets an error instead of changing what the safeguard checked or executes."""
    out = np.array(a, dtype=float)
    out.setflags(write=False)
    return out


def check_filter_noise(sensor: Any) -> None:
    """For an estimator plugin: the run-time filter divides by the innovation covariance ``C P Cᵀ + R``, which is
    singular as soon as the estimate is exact in a measured direction (``P0 = 0``, ``Q = 0``: a zero-noise scenario)
    unless the sensor noise ``R`` is positive definite; such an ``R`` is refused here, naming the cause
    (:class:`~safeguard_core.contract.errors.InputError`), instead of a singular matrix mid-run."""
    R = np.asarray(sensor.R, dtype=float)
    w = np.linalg.eigvalsh(R) if R.size else np.zeros(0)
    if w.size and not float(np.min(w)) > 0.0:
        raise InputError(
            "expected the sensor's noise covariance R to be positive definite (the filter divides by C P C^T + R), "
            f"got R with smallest eigenvalue {float(np.min(w)):g}: a noise-free sensor needs a small positive R"
        )
