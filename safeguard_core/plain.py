"""Plain data for JSON: numpy arrays and scalars, tuples and simple objects turned into lists/dicts."""
from __future__ import annotations

from typing import Any

import numpy as np


def to_plain(obj: Any) -> Any:
    """Recursively convert ``obj`` to JSON-ready data (objects with ``__dict__`` become ``{"type", ...}``)."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, (np.floating, np.integer, np.bool_)):
        return obj.item()
    if isinstance(obj, dict):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_plain(v) for v in obj]
    if hasattr(obj, "__dict__") and not isinstance(obj, type):
        return {"type": type(obj).__name__, **to_plain(vars(obj))}
    return obj
