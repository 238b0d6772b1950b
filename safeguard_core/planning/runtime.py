"""One robot, one filter step per call: the wrapper a real robot runs around any batched ``Estimator``."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..contract.checks import as_covariance, check_last_dim
from ..contract.errors import InputError
from ..contract.kinds import Estimator

__all__ = ["RuntimeFilter"]


class RuntimeFilter:
    """``RuntimeFilter(estimator, x0, P0, n_u=..., n_z=...).update(u, z) -> x̂``: the estimate and covariance of one
    robot, advanced by the estimator's batched ``step`` with one ``u`` and one ``z`` per call (``P0`` default: the
    estimator's own)."""

    def __init__(self, estimator: Estimator, x0: Any, P0: Any | None = None, *, n_u: int, n_z: int) -> None:
        self.estimator = estimator
        n_x = int(np.shape(estimator.P0)[-1])
        self.n_u, self.n_z = int(n_u), int(n_z)
        self.x = check_last_dim("x0", np.array(x0, dtype=float), n_x).copy()
        if self.x.ndim != 1:
            raise InputError(f"x0: expected shape ({n_x},), got shape {self.x.shape}")
        self.P = np.array(estimator.P0, dtype=float) if P0 is None else as_covariance("P0", P0, n_x)

    def update(self, u: Any, z: Any) -> np.ndarray:
        """Apply input ``u`` (the one used since the last call) and fuse measurement ``z``; returns ``x̂``."""
        u = check_last_dim("u", np.asarray(u, dtype=float), self.n_u)
        z = check_last_dim("z", np.asarray(z, dtype=float), self.n_z)
        if u.ndim != 1 or z.ndim != 1:
            raise InputError(
                f"{type(self).__name__}.update: expected one u and one z, got shapes {u.shape} and {z.shape}"
            )
        self.x, self.P = self.estimator.step(self.x, self.P, u, z)
        return self.x.copy()
