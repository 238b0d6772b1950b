"""Plain data in and out: TOML text read into dicts (``parse_toml``); numpy arrays and scalars, tuples and simple
objects turned into JSON-ready lists and dicts (``to_plain``).

JSON output is strict (RFC 8259 has no ``NaN``/``Infinity``): ``to_plain`` maps every non-finite float to
``None`` (JSON ``null``), so ``json.dumps(to_plain(x), allow_nan=False)`` never fails on a number and never
emits a token that other JSON readers reject.
"""

from __future__ import annotations

import math
import sys
from typing import Any

import numpy as np

from .errors import ScenarioError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover - exercised on 3.10 only
    import tomli as tomllib


def to_plain(obj: Any) -> Any:
    """Recursively convert ``obj`` to JSON-ready data (objects with ``__dict__`` become ``{"type", ...}``;
    NaN and ±inf become ``None``)."""
    if isinstance(obj, np.ndarray):
        return to_plain(obj.tolist())
    if isinstance(obj, np.generic):  # numpy scalars (float64 is also a float: convert first)
        obj = obj.item()
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return {"type": type(obj).__name__, **to_plain(vars(obj))}
    return obj


def parse_toml(text: str, origin: str) -> dict[str, Any]:
    """TOML ``text`` as a dict; a file that is not TOML is one ``ScenarioError`` line naming ``origin``."""
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{origin}: not a valid TOML file ({exc})") from None
    except RecursionError:
        raise ScenarioError(f"{origin}: not a usable TOML file (arrays or tables nested too deeply)") from None
